"""ONNX Runtime sessions for hierloc's networks: one provider policy and one TensorRT engine cache.

Both networks of the per-frame path, the retrieval student (:mod:`hierloc.localize.retrieval`) and the
XFeat local features (:mod:`hierloc.features.xfeat`), run through :func:`create_session` with the
``retrieval`` section's provider settings (``providers``, ``threads``, ``tensorrt_*``): the
providers asked for, in order, among those this onnxruntime build has (TensorRT > CUDA > CPU;
``onnxruntime-gpu`` replaces the ``onnxruntime`` module). A missing one is skipped with a warning
and the CPU always remains as the fallback. TensorRT engines of both models live in one cache
directory (``retrieval.tensorrt_cache_dir``); onnxruntime keys each engine by its graph.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..config import RetrievalConfig
from ..log import get_logger

logger = get_logger("inference")
_PROVIDER_MESSAGES_LOGGED: set[str] = set()

PROVIDER_NAMES = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}


class SessionError(ValueError):
    """onnxruntime cannot load a model file."""


def gpu_provider_available(config: RetrievalConfig | None) -> bool:
    """Whether ``config`` asks for a GPU provider this onnxruntime has."""
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    wanted = config.providers if config is not None else ["tensorrt", "cuda"]
    return any(name != "cpu" and PROVIDER_NAMES[name] in available for name in wanted)


def select_providers(config: RetrievalConfig, available: list[str] | None = None, what: str = "retrieval") -> list:
    """onnxruntime providers (with options) for ``config.providers``, in order, among ``available``.

    A requested provider this onnxruntime lacks is skipped with one log line per process naming
    ``what`` (the model); the CPU provider is always last, so a session can always be made.
    """
    import onnxruntime as ort

    available = list(ort.get_available_providers() if available is None else available)
    chosen: list = []
    missing = []
    for name in config.providers:
        provider = PROVIDER_NAMES[name]
        if provider not in available:
            missing.append(name)
            continue
        if name == "tensorrt":
            chosen.append(
                (
                    provider,
                    {
                        "trt_fp16_enable": bool(config.tensorrt_fp16),
                        "trt_engine_cache_enable": True,
                        "trt_engine_cache_path": str(tensorrt_cache_dir(config)),
                        "trt_max_workspace_size": int(config.tensorrt_workspace_mb) << 20,
                    },
                )
            )
        elif name == "cuda":
            chosen.append((provider, {}))
        else:
            chosen.append(provider)
    if missing:
        message = (
            f"{what}: onnxruntime here has no {', '.join(missing)} provider "
            f"(available: {', '.join(available)}); falling back to "
            f"{', '.join(p if isinstance(p, str) else p[0] for p in chosen) or 'CPUExecutionProvider'}"
        )
        # Not a Python warning with a source line. A profile that lists cpu too (the default:
        # tensorrt, cuda, cpu) asked for the best there is, so falling back on a CPU-only machine
        # is expected (info); one that named GPU providers only asked for a GPU it lacks (warning).
        if message not in _PROVIDER_MESSAGES_LOGGED:
            _PROVIDER_MESSAGES_LOGGED.add(message)
            logger.log(logging.INFO if "cpu" in config.providers else logging.WARNING, "%s", message)
    if not any((p if isinstance(p, str) else p[0]) == "CPUExecutionProvider" for p in chosen):
        chosen.append("CPUExecutionProvider")
    return chosen


def tensorrt_cache_dir(config: RetrievalConfig) -> Path:
    """The one engine cache directory of every model."""
    return Path(config.tensorrt_cache_dir).expanduser()


def create_session(path: Path, config: RetrievalConfig, what: str, graph: bytes | None = None):
    """An onnxruntime session for ``path`` under the shared provider policy (error names the file);
    ``graph``: the model's bytes, read from ``path`` already (a map's own retrieval graph)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = int(config.threads)
    options.inter_op_num_threads = 1
    # No busy-waiting between ops: spinning threads steal the core SIFT runs on beside the network
    # (measured: 2 spinning threads made the concurrent front 1.5x slower on 2 cores).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    providers = select_providers(config, what=what)
    if any(not isinstance(p, str) and p[0] == "TensorrtExecutionProvider" for p in providers):
        tensorrt_cache_dir(config).mkdir(parents=True, exist_ok=True)
    try:
        return ort.InferenceSession(graph if graph is not None else str(path), options, providers=providers)
    except Exception as error:  # onnxruntime raises its own exception types
        raise SessionError(f"{path}: onnxruntime cannot load the model ({error})") from None
