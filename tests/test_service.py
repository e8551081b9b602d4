"""The service keeps running past bad frames and writes every result durably."""

import json
import os

import cv2
import numpy as np
from helpers import drop_folder_service

from hierloc.config import load_profile
from hierloc.geometry import Camera
from hierloc.sources import pending_frames


class _Result:
    def __init__(self, success):
        self.success = success

    def to_dict(self):
        return {
            "success": self.success,
            "reason": "" if self.success else "no valid pose",
            "world_from_camera": np.eye(4).tolist() if self.success else None,
            "num_inliers": 20,
            "num_prior_frames": 10,
            "epsilon": 3.0,
            "timings_ms": {"total": 1.0},
        }


class _Localizer:
    """Stands in for hierloc.localizer.Localizer: succeeds on bright frames, raises on tiny ones."""

    def __init__(self):
        self.seen = []
        self.profile = load_profile("default")
        self.num_prior_frames, self.epsilon = 10, 3.0

    def localize(self, image, camera):
        self.seen.append(image.shape)
        if image.shape[0] < 8:
            raise RuntimeError("frame too small")
        return _Result(bool(image.mean() > 100))


def _write(path, value, size=(48, 64)):
    cv2.imwrite(str(path), np.full(size, value, dtype=np.uint8))
    return path


def test_service_survives_bad_frames_and_writes_lines(tmp_path):
    watch = tmp_path / "incoming"
    watch.mkdir()
    _write(watch / "a.png", 200)
    (watch / "b.png").write_bytes(b"not an image")  # unreadable
    _write(watch / "c.png", 10)
    _write(watch / "d.png", 200, size=(4, 4))  # not the camera's aspect: a bad frame
    _write(watch / ".e.png", 200)  # still being written by the camera: not touched
    os.utime(watch / "b.png", ns=(1, 1))  # arrival order: b first
    localizer = _Localizer()
    out = tmp_path / "poses.jsonl"
    latest = tmp_path / "latest.json"
    service = drop_folder_service(localizer, Camera("PINHOLE", 64, 48, (50, 50, 32, 24)), watch, out, latest)
    assert service.run(idle_exit_s=0.05) == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["name"] for line in lines] == ["b.png", "a.png", "c.png", "d.png"]
    assert [line["success"] for line in lines] == [False, True, False, False]
    assert "cannot read image" in lines[0]["reason"] and "intrinsics are for 64x48" in lines[3]["reason"]
    assert all(line["schema"] == 1 and line["frame"] == i for i, line in enumerate(lines))
    assert lines[1]["quaternion_wxyz"] == [1.0, 0.0, 0.0, 0.0] and lines[2]["translation"] is None
    assert sorted(p.name for p in (watch / "rejected").iterdir()) == ["b.png", "d.png"]
    assert sorted(p.name for p in (watch / "done").iterdir()) == ["a.png", "c.png"]
    assert json.loads(latest.read_text())["name"] == "d.png"
    assert [p.name for p in pending_frames(watch)] == []  # the dotfile is not a pending frame
    assert (watch / ".e.png").exists()


def test_service_max_frames_and_empty_folder(tmp_path):
    watch = tmp_path / "in"
    service = drop_folder_service(_Localizer(), None, watch, tmp_path / "out.jsonl", delete=True)
    assert service.run(idle_exit_s=0.01) == 0  # empty: exits when idle
    assert (tmp_path / "out.jsonl").read_text() == ""
    for i in range(3):
        _write(watch / f"{i}.png", 200)
    service = drop_folder_service(_Localizer(), None, watch, tmp_path / "out.jsonl", delete=True)
    service.run(max_frames=2)
    assert len((tmp_path / "out.jsonl").read_text().splitlines()) == 2
    assert len(pending_frames(watch)) == 1


def test_reload_closes_the_old_localizer_and_a_refused_one_keeps_it(tmp_path):
    """SIGHUP's reload: the replaced localizer is closed (its worker thread and sessions), and a
    reload that fails keeps the running one open."""

    class Closing(_Localizer):
        closed = False

        def close(self):
            self.closed = True

    watch = tmp_path / "incoming"
    watch.mkdir()
    first, second = Closing(), Closing()
    replies = iter([second, ValueError("bad profile")])

    def reload():
        reply = next(replies)
        if isinstance(reply, Exception):
            raise reply
        return reply

    service = drop_folder_service(first, Camera("PINHOLE", 64, 48, (50, 50, 32, 24)), watch, tmp_path / "p.jsonl", reload=reload)
    service._reload()
    assert service.localizer is second and first.closed and not second.closed
    service._reload()
    assert service.localizer is second and not second.closed
