"""The machine a benchmark ran on: every ``hierloc-bench`` report starts with it."""

from __future__ import annotations

import platform

import psutil


def machine_description() -> dict:
    import cv2
    import numpy as np
    import onnxruntime

    return {
        "cpu": platform.processor() or platform.machine(),
        "logical_cores": psutil.cpu_count(logical=True),
        "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "onnxruntime": onnxruntime.__version__,
        "platform": platform.platform(),
    }
