"""The service keeps running past bad frames and writes every result durably."""

import errno
import json
import os
import socket

import cv2
import numpy as np
import pytest
from helpers import CAMERA, drop_folder_service, write_png

from hierloc.cli.main import main as hierloc_main
from hierloc.config import load_profile
from hierloc.geometry import Camera
from hierloc.images import read_image
from hierloc.serve import service as service_module
from hierloc.serve import sources as sources_module
from hierloc.serve.sources import pending_frames
from hierloc.serve.systemd import ServiceError
from hierloc.stream.outputs import repair_torn_tail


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
    """Stands in for hierloc.localize.localizer.Localizer: succeeds on bright frames, raises on tiny ones."""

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


# --- the service: durable, degrading, single instance, refusing a map that cannot work --------
class _Ok:
    success = True

    def to_dict(self):
        return {"success": True, "reason": ""}


class _CountingLocalizer:
    profile = load_profile("default")

    def __init__(self, on_frame=None):
        self.on_frame = on_frame
        self.calls = 0

    def localize(self, image, camera):
        self.calls += 1
        if self.on_frame:
            self.on_frame(self.calls)
        return _Ok()


def _service(tmp_path, localizer=None, **kwargs):
    watch = tmp_path / "in"
    watch.mkdir(exist_ok=True)
    return drop_folder_service(localizer or _CountingLocalizer(), None, watch, tmp_path / "poses.jsonl", **kwargs), watch


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_service_non_utf8_frame_is_processed(tmp_path):
    service, watch = _service(tmp_path)
    write_png(os.path.join(os.fsencode(watch), b"x\xff.png"))
    service.run(idle_exit_s=0.05)
    assert [r["success"] for r in _lines(tmp_path / "poses.jsonl")] == [True]
    assert os.listdir(os.fsencode(watch / "done")) == [b"x\xff.png"]


def test_service_repairs_a_torn_tail(tmp_path):
    out = tmp_path / "poses.jsonl"
    out.write_text('{"name": "old.png", "success": true}\n{"name": "torn.png", "succ')
    assert repair_torn_tail(out) == {"name": "old.png", "success": True}
    assert out.read_text() == '{"name": "old.png", "success": true}\n'
    out.write_text('{"name": "torn.png", "succ')  # no complete line at all
    service, watch = _service(tmp_path)
    write_png(watch / "torn.png")  # its record was torn: it was never retired, so it is redone
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(out)] == ["torn.png"]


def test_service_persists_before_retiring_and_waits_out_a_full_disk(tmp_path, monkeypatch):
    service, watch = _service(tmp_path)
    service.io_retry_s = 0.001
    write_png(watch / "a.png")
    real_fsync = os.fsync
    state = {"full": True}

    def fsync(fd):
        if state["full"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(service_module.os, "fsync", fsync)
    assert service.process(watch / "a.png") is None
    assert (watch / "a.png").exists()  # not retired: its result is not on disk
    assert (tmp_path / "poses.jsonl").read_bytes() == b""  # the failed append was cut back
    state["full"] = False
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png"]
    assert (watch / "done" / "a.png").exists() and service.io_errors == 1


def test_service_moves_across_filesystems_and_survives_vanished_frames(tmp_path, monkeypatch):
    real_replace = os.replace

    def replace(src, dst):
        if "done" in str(dst) and not os.path.basename(dst).startswith("."):
            if os.path.basename(src).endswith(".part"):
                return real_replace(src, dst)
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real_replace(src, dst)

    monkeypatch.setattr(service_module.os, "replace", replace)
    watch = tmp_path / "in"

    def vanish(call):
        if call == 2:
            (watch / "b.png").unlink()  # the camera side deleted it while it was localized

    service, watch = _service(tmp_path, _CountingLocalizer(vanish), done=tmp_path / "elsewhere" / "done")
    for i, name in enumerate(["a.png", "b.png", "c.png"]):
        write_png(watch / name)
        os.utime(watch / name, ns=(i + 1, i + 1))
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png", "b.png", "c.png"]
    assert sorted(os.listdir(tmp_path / "elsewhere" / "done")) == ["a.png", "c.png"]
    assert read_image(tmp_path / "elsewhere" / "done" / "a.png").shape == (48, 64)
    assert sorted(p.name for p in watch.iterdir() if p.is_file() and not p.name.startswith(".")) == []


def test_service_full_done_disk_across_filesystems_leaves_no_partial_copy(tmp_path, monkeypatch):
    def replace(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    def copyfile(src, dst):
        with open(dst, "wb") as handle:
            handle.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(service_module.os, "replace", replace)
    monkeypatch.setattr(sources_module.shutil, "copyfile", copyfile)
    service, watch = _service(tmp_path, done=tmp_path / "other" / "done")
    service.io_retry_s = 0.001
    write_png(watch / "a.png")
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png"]
    assert (watch / "a.png").exists()  # kept: neither moved nor lost
    assert os.listdir(tmp_path / "other" / "done") == []  # no ".a.png.part" left


def test_service_unmovable_frame_is_not_redone(tmp_path, monkeypatch):
    def replace(src, dst):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(service_module.os, "replace", replace)
    service, watch = _service(tmp_path)
    service.io_retry_s = 0.001
    write_png(watch / "a.png")
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(tmp_path / "poses.jsonl")] == ["a.png"]  # once, not in a loop
    assert (watch / "a.png").exists() and service.io_errors == 1


def test_service_restart_between_write_and_retire_adds_no_duplicate(tmp_path):
    out = tmp_path / "poses.jsonl"
    out.write_text('{"name": "a.png", "success": true}\n')
    service, watch = _service(tmp_path)
    write_png(watch / "a.png")
    service.run(idle_exit_s=0.05)
    assert [r["name"] for r in _lines(out)] == ["a.png"] and (watch / "done" / "a.png").exists()


def test_second_service_instance_refuses_to_start(tmp_path):
    first, watch = _service(tmp_path)
    with pytest.raises(ServiceError, match="another hierloc serve is running"):
        drop_folder_service(_CountingLocalizer(), None, watch, tmp_path / "other.jsonl")
    with pytest.raises(ServiceError, match="another hierloc serve is running"):
        drop_folder_service(_CountingLocalizer(), None, tmp_path / "in2", tmp_path / "poses.jsonl")
    first.close()
    drop_folder_service(_CountingLocalizer(), None, watch, tmp_path / "poses.jsonl").close()  # free again


def test_serve_refuses_a_map_whose_retrieval_does_not_fit_before_ready(saved, tmp_path, monkeypatch, capsys):
    _, path = saved  # descriptors of dim 16 from no known model: the shipped student cannot use them
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    address = str(tmp_path / "notify.sock")
    receiver.bind(address)
    receiver.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    code = hierloc_main(
        [
            "serve",
            "--map",
            str(path),
            "--camera",
            CAMERA,
            "--watch",
            str(tmp_path / "in"),
            "--out",
            str(tmp_path / "poses.jsonl"),
            "--prior",
            "retrieval",
            "--max-frames",
            "1",
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "prior 'retrieval' cannot run on this map" in err and "dimension 16" in err, err
    with pytest.raises(BlockingIOError):
        receiver.recv(100)  # no READY was sent
    receiver.close()
