"""``hierloc serve --source bag:PATH?topic=...``: a ROS bag played as a camera would deliver it
(:class:`BagSource`, a :class:`hierloc.serve.sources.StreamSource`; the ``[ros]`` extra)."""

from __future__ import annotations

import time
from pathlib import Path
from urllib.parse import parse_qs

import cv2
import numpy as np

from .sources import Frame, SourceError, StreamSource


# ``hierloc serve --source bag:PATH?topic=/camera/image_raw`` (issue 20): a ROS bag played as the
# camera delivered it, at its recorded rate (the image header stamps' spacing) or at ``--rate`` Hz
# (``0``: each frame once the previous one was taken). Options after ``?``, ``&``-separated:
# ``topic`` (the image topic, required), ``camera_info`` (default: beside the image topic).
#
# Each frame is decoded after its tick (a driver's decode counts in the latency, as for played
# files) and carries its header stamp: the service's records get ``stamp`` (float seconds).
# Intrinsics come from the camera_info topic (undistorted once per camera) unless ``--camera`` or
# ``--calibration`` is given.
def parse_bag_spec(spec: str) -> tuple[Path, str, str | None]:
    """``bag:PATH?topic=T&camera_info=C`` -> (path, topic, camera_info topic or None)."""
    body = spec[len("bag:") :]
    path, _, query = body.partition("?")
    options = parse_qs(query, keep_blank_values=True)
    unknown = sorted(set(options) - {"topic", "camera_info"})
    if not path or unknown or not options.get("topic") or not options["topic"][0]:
        raise SourceError(f"{spec}: expected bag:PATH?topic=/camera/image_raw[&camera_info=/camera/camera_info]")
    camera_info = options.get("camera_info", [None])[0] or None
    return Path(path), options["topic"][0], camera_info


class BagSource(StreamSource):
    finite = True

    def __init__(self, spec: str, rate: float | None = None, loop: bool = False, camera=None, max_pixels: int = 1 << 24):
        from ..formats.rosbag import BagFrames

        super().__init__()
        path, topic, camera_info = parse_bag_spec(spec)
        if rate is not None and not (rate >= 0 and np.isfinite(rate)):
            raise SourceError(f"--rate must be >= 0 Hz, got {rate}")
        self.frames = BagFrames(path, topic, camera_info, camera, None, max_pixels=max_pixels, lazy=True)
        self.camera = self.frames.camera
        self.rate, self.loop = rate, loop
        self.finite = not loop
        speed = "its recorded rate" if rate is None else f"{rate:g} Hz"
        self.status = f"playing {path.name} {topic} at {speed}"

    def _capture(self) -> None:
        tick = 0
        start = time.monotonic()
        while not self._stop.is_set():
            count, first, loop_start = 0, None, 0.0
            for frame in self.frames:
                count += 1
                if self.rate is None:  # the recorded spacing of the header stamps, from the first frame's arrival
                    if first is None:
                        first, loop_start = frame.stamp_ns, time.monotonic()
                    due = loop_start + (frame.stamp_ns - first) / 1e9
                elif self.rate > 0:
                    due = start + tick / self.rate
                else:
                    due = None
                    while not self.slot.empty():  # lockstep: wait until the service took the last one
                        if self._stop.wait(0.002):
                            return
                if due is not None and self._stop.wait(max(0.0, due - time.monotonic())):
                    return
                tick += 1
                capture_time = time.time()
                try:
                    decoded = self.frames.decode(frame)
                    image, error = decoded.image, decoded.problem
                except (ValueError, OSError, cv2.error) as problem:
                    image, error = None, str(problem)
                self._deliver(Frame(self.delivered, frame.name, capture_time, image, error, stamp=frame.stamp))
                if self._stop.is_set():
                    return
            if not self.loop or count == 0:
                self.status = "ended" if count else "no frames"
                return
