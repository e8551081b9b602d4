"""Issue 23: every input surface validated where it enters (hierloc.formats.inputs, hierloc.formats.calibration).
One test (or more) per item of the issue, then the "decide and document" list. The fuzz tests of
the same surfaces are in test_fuzz_inputs.py."""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import re
import signal
import socket
import struct
import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from helpers import drop_folder_service, small_map, write_manifest

from hierloc.build.builder import build_map_from_colmap
from hierloc.cli.main import main as hierloc_main
from hierloc.config import load_profile
from hierloc.formats import inputs
from hierloc.formats.colmap import (
    ColmapError,
    ColmapImage,
    read_cameras_text,
    read_images_binary,
    read_model,
    read_points3D_text,
    write_images_binary,
)
from hierloc.formats.kapture import KaptureError, read_kapture
from hierloc.formats.queries import load_dataset_queries, load_queries_gt
from hierloc.formats.tum import read_tum
from hierloc.geometry import Camera
from hierloc.localize.localizer import Localizer
from hierloc.map import MANIFEST, Map, MapError
from hierloc.serve import service as service_module
from hierloc.serve.service import Service
from hierloc.serve.sources import CameraSource, SourceError, VideoFileSource, load_calibration
from hierloc.stream.outputs import JsonlOutput, LatestOutput, OutputError, StdoutOutput, open_output
from hierloc.stream.replay import read_done

CAMERA = "PINHOLE 64 48 50 50 32 24"
IDENTITY = "1 0 0 0 0 0 0"


def write_png(path, image=None) -> None:
    rng = np.random.default_rng(0)
    ok, data = cv2.imencode(".png", rng.integers(0, 256, (48, 64), dtype=np.uint8) if image is None else image)
    assert ok
    with open(path, "wb") as handle:
        handle.write(data.tobytes())


def _serve(tmp_path, *extra):
    """``hierloc serve`` on a folder of one image, with the given outputs; the map need not exist:
    every argument is checked before anything loads."""
    frames = tmp_path / "frames"
    frames.mkdir(exist_ok=True)
    write_png(frames / "a.png")
    return hierloc_main(["serve", "--map", str(tmp_path / "map"), "--camera", CAMERA, "--source", str(frames), "--rate", "0", *extra])


# --- 1. two outputs that are the same file; --latest onto a file that is not ours ------------
def test_item1_same_file_outputs_and_foreign_latest_refused(tmp_path, capsys):
    log = tmp_path / "p" / "b.jsonl"
    log.parent.mkdir()
    log.write_text('{"schema": 1, "frame": 0}\n{"schema": 1, "frame": 1}\n')
    assert _serve(tmp_path, "--out", str(log), "--latest", str(log)) == 2
    assert "the same file as --output jsonl:" in capsys.readouterr().err
    (tmp_path / "p" / "link.jsonl").symlink_to("b.jsonl")
    os.link(log, tmp_path / "p" / "hard.jsonl")
    for other in ("link.jsonl", "hard.jsonl"):  # links resolved: the same file by another name
        assert _serve(tmp_path, "--out", str(log), "--latest", str(tmp_path / "p" / other)) == 2
        assert "the same file" in capsys.readouterr().err
    assert _serve(tmp_path, "--out", str(log), "--output", f"jsonl:{tmp_path / 'p' / 'link.jsonl'}") == 2
    assert "the same file" in capsys.readouterr().err
    watch = ["--map", str(tmp_path / "map"), "--camera", CAMERA, "--watch", str(tmp_path / "in"), "--out", str(tmp_path / "w.jsonl")]
    assert hierloc_main(["serve", *watch, "--done", str(tmp_path / "in")]) == 2  # every frame redone forever
    err = capsys.readouterr().err
    assert "--done" in err and "the same file as --watch" in err
    assert _serve(tmp_path, "--out", str(tmp_path / "new.jsonl"), "--latest", str(log)) == 2  # a log of many records
    assert "is not a hierloc pose record; refusing to replace it" in capsys.readouterr().err
    assert log.read_text().count("\n") == 2  # nothing was touched
    (tmp_path / "latest.json").write_text(json.dumps({"schema": 1, "frame": 3, "name": "x"}))
    inputs.check_outputs([("--latest", tmp_path / "latest.json")], replaced=("--latest",))  # ours: replaced
    watch = tmp_path / "in"
    watch.mkdir()
    with pytest.raises(ValueError, match="the same file as jsonl:"):  # the Python API of the service too
        drop_folder_service(_Localizer(), None, watch, tmp_path / "p.jsonl", latest=tmp_path / "p.jsonl")
    assert not (tmp_path / "p.jsonl").exists()


def test_item1_replay_outputs_must_not_be_inputs_or_each_other(saved, tmp_path, capsys):
    _, path = saved
    images = tmp_path / "images"
    images.mkdir()
    write_png(images / "q.png")
    queries = tmp_path / "queries.txt"
    queries.write_text(f"q.png {CAMERA}\n")
    base = ["replay", "--map", str(path), "--images", str(images), "--queries", str(queries), "--prior", "all"]
    assert hierloc_main([*base, "--out", str(queries)]) == 2
    assert "the same file as an input" in capsys.readouterr().err
    assert queries.read_text() == f"q.png {CAMERA}\n"  # the query list is still there
    assert hierloc_main([*base, "--out", str(tmp_path / "a.jsonl"), "--report", str(tmp_path / "a.jsonl")]) == 2
    assert "--report" in capsys.readouterr().err


# --- 2. a principal point outside the image, on every path --------------------------------------
def test_item2_principal_point_outside_the_image_refused_on_every_path(saved, tmp_path):
    with pytest.raises(ValueError, match=r"principal point \(9000.0, 247.37\) outside the 640x480 image"):
        Camera("PINHOLE", 640, 480, (1520.4, 1525.9, 9000.0, 247.37))  # the Python API's cameras
    for text in ("PINHOLE 64 48 50 50 64 24", "PINHOLE 64 48 50 50 32 0", "SIMPLE_RADIAL 64 48 50 -1 24 0.1"):
        with pytest.raises(ValueError, match="principal point"):
            Camera.from_string(text)  # --camera and query lists
    (tmp_path / "q.txt").write_text(f"a.png {CAMERA}\nb.png PINHOLE 640 480 1520.4 1525.9 9000 247.37\n")
    with pytest.raises(ColmapError, match=r"q.txt:2: .*principal point"):
        load_dataset_queries(tmp_path / "q.txt")
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 -3 240\n")
    with pytest.raises(ColmapError, match=r"cameras.txt:1: .*principal point"):
        read_cameras_text(tmp_path / "cameras.txt")  # map build's and import's cameras
    _, map_path = saved
    manifest = json.loads((map_path / MANIFEST).read_text())
    manifest["cameras"][0]["params"][2] = 9000.0
    write_manifest(map_path, manifest)
    with pytest.raises(MapError, match="principal point"):
        Map.load(map_path, verify=False)  # a map's cameras
    with pytest.raises(ValueError, match="expected a hierloc.geometry.Camera"):
        inputs.check_camera(SimpleNamespace(K=np.eye(3), width=640, height=480), "localize(camera=...)")


def test_item2_python_api_checks_the_camera_and_the_image():
    profile = load_profile("default").replace(localizer={"prior": "all"})
    localizer = Localizer(small_map(), profile, warm_up=False)
    camera = Camera.from_string("PINHOLE 640 480 500 501 320.5 240.5")
    with pytest.raises(ValueError, match="expected a hierloc.geometry.Camera"):
        localizer.localize(np.zeros((480, 640), np.uint8), "PINHOLE 640 480 500 501 320.5 240.5")
    with pytest.raises(ValueError, match="image is None"):
        localizer.localize(None, camera)  # was AttributeError
    with pytest.raises(ValueError, match="image depth int32 is not supported"):
        localizer.localize(np.zeros((480, 640), np.int32), camera)
    assert localizer.localize(np.zeros((480, 640), np.uint16), camera).success is False  # read, no keypoints


# --- 3. distortion_model read, not taken for plumb-bob ------------------------------------------
def _ros_calibration(path, model: str, coefficients, extra: str = "") -> None:
    path.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        f"  data: [525.0, 0, 319.5, 0, 526.0, 239.5, 0, 0, 1]\ndistortion_model: {model}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: {len(coefficients)}\n  data: {list(coefficients)}\n{extra}"
    )


@pytest.mark.parametrize(
    "model, coefficients, extra, problem",
    [
        ("equidistant", [0.1, 0.01, 0.0, 0.0], "", "'equidistant' is a fisheye model"),
        ("fisheye", [0.1, 0.01, 0.0, 0.0], "", "'fisheye' is a fisheye model"),
        ("plumb_bob", [0.1, 0.01, 0.0, 0.0], "fisheye_model: 1\n", "fisheye_model: 1"),
        ("rational_polynomial", [0.1, 0.01, 0, 0, 0, 0.2, 0, 0], "", "rational_polynomial with k3..k6"),
        ("rational_polynomial", [0.1, 0.01, 0, 0, 0], "", "rational_polynomial with k3..k6"),
        ("double_sphere", [0.1, 0.01], "", "distortion_model 'double_sphere' is not supported"),
        ("[1, 2]", [0.1, 0.01, 0, 0], "", "distortion_model must be a name"),
    ],
)
def test_item3_distortion_models_not_implemented_are_refused_by_name(tmp_path, model, coefficients, extra, problem):
    _ros_calibration(tmp_path / "c.yaml", model, coefficients, extra)
    with pytest.raises(SourceError, match=problem.replace("[", r"\[").replace("(", r"\(")) as error:
        load_calibration(tmp_path / "c.yaml")
    assert "c.yaml" in str(error.value)


def test_item3_models_hierloc_implements_are_read(tmp_path):
    for model in ("plumb_bob", "rational_polynomial"):
        coefficients = [0.1, -0.2, 0.001, 0.002] + [0.0] * (4 if model == "rational_polynomial" else 1)
        _ros_calibration(tmp_path / f"{model}.yaml", model, coefficients)
        camera = load_calibration(tmp_path / f"{model}.yaml")
        assert camera.model == "OPENCV" and camera.params == (525.0, 526.0, 320.0, 240.0, 0.1, -0.2, 0.001, 0.002)


# --- 4. duplicates in every reader, naming the line -----------------------------------------------
def test_item4_duplicate_ids_and_names_refused_in_colmap_text(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    (tmp_path / "points3D.txt").write_text("")
    image = "{id} 1 0 0 0 0 0 {tz} 1 {name}\n\n"
    for body, problem in [
        (
            image.format(id=1, tz=0, name="a.png") + image.format(id=1, tz=5, name="b.png"),
            "images.txt:3: duplicate IMAGE_ID 1 .*images.txt:1",
        ),
        (image.format(id=1, tz=0, name="a.png") + image.format(id=2, tz=5, name="a.png"), "images.txt:3: duplicate image NAME 'a.png'"),
    ]:
        (tmp_path / "images.txt").write_text(body)
        with pytest.raises(ColmapError, match=problem):
            read_model(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n# again\n1 PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(ColmapError, match="cameras.txt:3: duplicate CAMERA_ID 1"):
        read_cameras_text(tmp_path / "cameras.txt")
    (tmp_path / "points3D.txt").write_text("7 0 0 1 0 0 0 0.5\n7 0 0 2 0 0 0 0.5\n")
    with pytest.raises(ColmapError, match="points3D.txt:2: duplicate POINT3D_ID 7"):
        read_points3D_text(tmp_path / "points3D.txt")


def test_item4_duplicates_refused_in_colmap_binary(tmp_path):
    one = {1: ColmapImage(1, np.array([1.0, 0, 0, 0]), np.zeros(3), 1, "a.png")}
    write_images_binary(one, tmp_path / "one.bin")
    record = (tmp_path / "one.bin").read_bytes()[8:]
    (tmp_path / "images.bin").write_bytes(struct.pack("<Q", 2) + record + record)
    with pytest.raises(ColmapError, match="images.bin: record 1: duplicate image id 1"):
        read_images_binary(tmp_path / "images.bin")
    two = {i: ColmapImage(i, np.array([1.0, 0, 0, 0]), np.full(3, float(i)), 1, "a.png") for i in (1, 2)}
    write_images_binary(two, tmp_path / "images.bin")
    with pytest.raises(ColmapError, match="record 1: duplicate image name 'a.png'"):
        read_images_binary(tmp_path / "images.bin")


def test_item4_duplicates_refused_in_kapture_query_lists_ground_truth_and_trajectories(tmp_path):
    sensors = tmp_path / "k" / "sensors"
    sensors.mkdir(parents=True)
    (sensors / "sensors.txt").write_text("cam, cam, camera, PINHOLE, 64, 48, 50, 50, 32, 24\n")
    (sensors / "trajectories.txt").write_text(f"0, cam, {IDENTITY.replace(' ', ', ')}\n1, cam, {IDENTITY.replace(' ', ', ')}\n")
    (sensors / "records_camera.txt").write_text("0, cam, a.png\n1, cam, a.png\n")
    with pytest.raises(KaptureError, match=r"records_camera.txt:2: duplicate image path 'a.png'"):
        read_kapture(tmp_path / "k")
    (sensors / "trajectories.txt").write_text(f"0, cam, {IDENTITY.replace(' ', ', ')}\n0, cam, 1, 0, 0, 0, 5, 0, 0\n")
    with pytest.raises(KaptureError, match=r"trajectories.txt:2: duplicate pose \(timestamp, device id\) \(0, 'cam'\)"):
        read_kapture(tmp_path / "k")
    (tmp_path / "q.txt").write_text(f"a.png {CAMERA}\nb.png {CAMERA}\na.png {CAMERA}\n")
    with pytest.raises(ColmapError, match=r"q.txt:3: duplicate query name 'a.png' \(first at .*q.txt:1\)"):
        load_dataset_queries(tmp_path / "q.txt")
    (tmp_path / "gt.txt").write_text(f"# header\na.png {IDENTITY}\na.png 1 0 0 0 9 9 9\n")
    with pytest.raises(ColmapError, match=r"gt.txt:3: duplicate query name 'a.png'"):
        load_queries_gt(tmp_path / "gt.txt")
    (tmp_path / "t.tum").write_text("1.5 0 0 0 0 0 0 1\n1.5 1 1 1 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"t.tum:2: duplicate timestamp 1.5"):
        read_tum(tmp_path / "t.tum")
    good = {"schema": 1, "frame": 0, "name": "a.png", "success": False, "reason": "x", "timings_ms": {}}
    (tmp_path / "poses.jsonl").write_text(json.dumps(good) + "\n" + json.dumps({**good, "frame": 1}) + "\n")
    with pytest.raises(ValueError, match=r"poses.jsonl:2: duplicate query name 'a.png'"):
        read_done(tmp_path / "poses.jsonl")


# --- 5. unix: path of 108+ bytes; every failed send counted -----------------------------------------
def test_item5_unix_output_checked_at_start_and_failed_sends_counted(tmp_path, caplog):
    long_path = str(tmp_path / ("s" * (120 - len(str(tmp_path)))))
    with pytest.raises(OutputError, match=r"socket path is \d+ bytes, longer than AF_UNIX allows \(107\)"):
        open_output(f"unix:{long_path}")
    with pytest.raises(OutputError, match="does not exist"):
        open_output(f"unix:{tmp_path / 'missing' / 'pose.sock'}")
    output = open_output(f"unix:{tmp_path / 'pose.sock'}")  # no consumer yet: accepted, sends counted
    service = Service(_Localizer(), None, source=_Frames([np.zeros((48, 64), np.uint8)] * 3), outputs=[output])
    with caplog.at_level(logging.WARNING, logger="hierloc"):
        for _ in range(3):
            frame, _ = service.source.next_frame(0)
            service.process(frame)
    assert output.lost == 3 and service.undelivered == 3 and "3 undelivered" in service.status_line()
    assert sum("record not delivered" in r.getMessage() for r in caplog.records) == 1  # the first of a run
    consumer = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    consumer.bind(str(tmp_path / "pose.sock"))
    try:
        output.send(b'{"schema":1}\n')
        assert consumer.recv(100) == b'{"schema":1}\n' and output.sent == 1
    finally:
        consumer.close()
        output.close()


# --- 6. standard output closed: refused at start; closed while serving: dropped, the others go on ----
class _Ok:
    success = True

    def to_dict(self):
        return {"success": True, "reason": "", "world_from_camera": np.eye(4).tolist()}


class _Localizer:
    profile = load_profile("default")

    def __init__(self):
        self.calls = 0

    def localize(self, image, camera):
        self.calls += 1
        return _Ok()


class _Frames:
    """A finite stream of arrays (what a capture thread delivers)."""

    finite = True
    status = "test frames"
    dropped_total = 0
    lock_path = None
    io_errors = 0
    sequential = True

    def __init__(self, images):
        self.images = list(images)
        self.index = 0

    def start(self):
        return self

    def stop(self):
        pass

    def next_frame(self, timeout):
        if self.index >= len(self.images):
            return None, 0
        self.index += 1
        return service_module_frame(self.index - 1, self.images[self.index - 1]), 0

    @property
    def ended(self):
        return self.index >= len(self.images)

    def retire(self, frame, ok):
        pass

    def forget_pending(self):
        pass


def service_module_frame(index, image):
    from hierloc.serve.sources import Frame

    return Frame(index, f"camera:{index}", 0.0, image)


def test_item6_stdout_closed_refused_at_start_and_dropped_while_serving(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(sys, "stdout", None)  # what Python gives a program started with >&-
    with pytest.raises(OutputError, match="standard output is closed"):
        open_output("stdout")
    monkeypatch.undo()

    class _Closed:
        def write(self, data):
            raise OSError(errno.EBADF, "Bad file descriptor")

        def flush(self):
            pass

    stdout = StdoutOutput()
    monkeypatch.setattr(sys, "stdout", SimpleNamespace(buffer=_Closed(), closed=False, fileno=lambda: 1))
    log = JsonlOutput(tmp_path / "poses.jsonl")
    frames = [np.zeros((48, 64), np.uint8)] * 5
    service = Service(_Localizer(), None, source=_Frames(frames), outputs=[stdout, log])
    with caplog.at_level(logging.ERROR, logger="hierloc"):
        assert service.run() == 0
    monkeypatch.undo()
    assert len((tmp_path / "poses.jsonl").read_text().splitlines()) == 5  # the jsonl output lost nothing
    assert stdout.lost == 1 and stdout.broken and stdout not in service.outputs
    assert sum("dropped" in r.getMessage() for r in caplog.records) == 1


# --- 7. calibration files that are not calibrations --------------------------------------------------
def _opencv_calibration(path, K=((525.0, 0, 319.5), (0, 526.0, 239.5), (0, 0, 1)), distortion=(0.1, -0.2, 0.001, 0.002, 0.0)):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 640)
    storage.write("image_height", 480)
    storage.write("camera_matrix", np.asarray(K, dtype=np.float64))
    storage.write("distortion_coefficients", np.asarray(distortion, dtype=np.float64).reshape(1, -1))
    storage.release()


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(50), "a binary file (a PNG image), not a calibration file"),
        (b"\xff\xfe\x00\x00garbage", "binary file"),
        (b"\xc3\x28 not utf-8", "not UTF-8 text"),
        (b"[" * 5000 + b"]" * 5000, "nested deeper than 32 levels"),
        (b"a:\n" + b"".join(b" " * (2 * i) + b"b:\n" for i in range(1, 60)), "nested deeper than 32 levels"),
        (b"a: &x [1]\nb: *x\n", "anchors and aliases"),
        (b"- 1\n- 2\n", "expected a mapping with camera_matrix, got list"),
        (b"camera_matrix: 'fx fy cx cy'\nimage_width: 640\nimage_height: 480\n", "camera_matrix must be a matrix"),
        (b"camera_matrix: [1, 2, 3]\nimage_width: 640\nimage_height: 480\n", "camera_matrix must be 3x3"),
        (b"camera_matrix: {rows: 3, cols: 3, data: 7}\nimage_width: 640\nimage_height: 480\n", "camera_matrix.data must be a list"),
        (b"camera_matrix: {rows: true, cols: 3, data: []}\nimage_width: 640\nimage_height: 480\n", "camera_matrix.rows must be an integer"),
        (b"camera_matrix: [[1, 0, 320], [0, 1, 240], [0, 0, .nan]]\nimage_width: 640\nimage_height: 480\n", "expected a finite number"),
        (b"camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\nimage_width: '640'\nimage_height: 480\n", "image_width must be an integer"),
        (b"camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\nimage_width: true\nimage_height: 480\n", "image_width must be an integer"),
        (b"camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\nimage_width: 640\n", "missing image_height"),
        (b"camera_matrix: [500, 0, 9000, 0, 500, 240, 0, 0, 1]\nimage_width: 640\nimage_height: 480\n", "principal point"),
        (b"<?xml version='1.0'?>\n<opencv_storage>\n</opencv_storage>\n", "an XML file"),
        (b"%YAML:1.0\ncamera_matrix: !!python/object/apply:os.system ['true']\n", "not a YAML calibration"),
    ],
)
def test_item7_calibration_files_that_are_not_calibrations_are_refused_cleanly(tmp_path, content, problem):
    (tmp_path / "c.yaml").write_bytes(content)
    with pytest.raises(SourceError, match=problem.replace("(", r"\(").replace(")", r"\)")) as error:
        load_calibration(tmp_path / "c.yaml")
    assert "c.yaml" in str(error.value) and len(str(error.value)) < 600


def test_item7_calibration_size_capped_before_reading_and_good_layouts_read(tmp_path, monkeypatch):
    (tmp_path / "big.yaml").write_bytes(b"#" * (inputs.MAX_CALIBRATION_BYTES + 1))
    monkeypatch.setattr("builtins.open", None)  # refused from its size alone: never opened
    with pytest.raises(SourceError, match="larger than a calibration file may be"):
        load_calibration(tmp_path / "big.yaml")
    monkeypatch.undo()
    _opencv_calibration(tmp_path / "cv.yaml")
    expected = Camera("OPENCV", 640, 480, (525.0, 526.0, 320.0, 240.0, 0.1, -0.2, 0.001, 0.002))
    assert load_calibration(tmp_path / "cv.yaml") == expected  # OpenCV's own writer
    (tmp_path / "bom.yaml").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "cv.yaml").read_bytes())
    assert load_calibration(tmp_path / "bom.yaml") == expected  # a byte-order mark is not a problem
    (tmp_path / "flat.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_matrix: [525.0, 0, 319.5, 0, 526.0, 239.5, 0, 0, 1]\n"
        "distortion_coefficients: [0.1, -0.2, 0.001, 0.002]\n"
    )
    assert load_calibration(tmp_path / "flat.yaml") == expected  # plain lists are unambiguous
    # OpenCV's calibration sample writes more than the intrinsics: read past it
    text = (tmp_path / "cv.yaml").read_text() + 'fisheye_model: 0\nimage_points: !!opencv-nd-matrix\n  sizes: [2, 1]\n  dt: "2f"\n'
    (tmp_path / "sample.yaml").write_text(text + "  data: [1., 2., 3., 4.]\navg_reprojection_error: 0.3\n")
    assert load_calibration(tmp_path / "sample.yaml") == expected


# --- 8. every frame's size checked before work ------------------------------------------------------
def test_item8_frames_over_max_image_pixels_refused_from_every_source(tmp_path):
    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for _ in range(3):
        writer.write(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    with pytest.raises(SourceError, match=r"the video is 64x48 pixels, more than features.max_image_pixels \(1000\)"):
        VideoFileSource(video, 0, max_pixels=1000)  # refused before a frame is decoded
    assert VideoFileSource(video, 0, max_pixels=64 * 48).max_pixels == 64 * 48

    class _Huge:
        def isOpened(self):
            return True

        def read(self):
            return True, np.zeros((100, 100), np.uint8)

        def release(self):
            pass

    camera = CameraSource("/dev/video9", open_capture=lambda spec: _Huge(), max_pixels=1000).start()
    try:
        frame, _ = camera.next_frame(timeout=5)
    finally:
        camera.stop()
    assert frame.image is None and "frame is 100x100 pixels, more than features.max_image_pixels (1000)" in frame.error
    localizer = _Localizer()
    localizer.profile = load_profile("default").replace(features={"max_image_pixels": 1000})
    service = Service(localizer, None, source=_Frames([np.zeros((100, 100), np.uint8)]), outputs=[])
    record = service.process(service.source.next_frame(0)[0])
    assert record["reason"].startswith("bad frame: frame is 100x100 pixels") and localizer.calls == 0


# --- 9. outputs inside a map; a map save over foreign files ------------------------------------------
def test_item9_outputs_inside_a_map_refused_and_map_save_keeps_foreign_files(saved, tmp_path, capsys):
    original, path = saved
    images = tmp_path / "images"
    images.mkdir()
    args = ["--map", str(path), "--images", str(images), "--queries", str(tmp_path / "q"), "--gt", str(tmp_path / "gt")]
    assert hierloc_main(["evaluate", *args, "--out", str(path / "eval"), "--no-plots"]) == 2
    assert "inside the hierloc map" in capsys.readouterr().err and not (path / "eval").exists()
    assert hierloc_main(["evaluate", *args, "--out", str(path), "--no-plots"]) == 2
    assert "the same file as --map" in capsys.readouterr().err
    write_png(images / "q.png")
    replay = ["replay", "--map", str(path), "--images", str(images), "--camera", CAMERA, "--prior", "all"]
    assert hierloc_main([*replay, "--out", str(path / "poses.jsonl")]) == 2
    assert "inside the hierloc map" in capsys.readouterr().err
    (path / "results").mkdir()
    (path / "results" / "report.json").write_text("{}")
    with pytest.raises(MapError, match=r"holds files that are not the map's \(results\); refusing to replace it"):
        small_map(seed=3).save(path)
    assert (path / "results" / "report.json").read_text() == "{}"
    assert Map.load(path).num_points == original.num_points  # the old map is untouched
    (path / "results" / "report.json").unlink()
    (path / "results").rmdir()
    small_map(seed=3).save(path)  # only the map's own files: replaced as before


# --- 10. evaluate --resume over a bad record; numbers that are not numbers ----------------------------
def test_item10_resumed_records_checked_and_nan_arguments_refused(tmp_path, capsys):
    good = {"schema": 1, "frame": 0, "name": "a.png", "success": True, "reason": "", "timings_ms": {"total": 1.0}}
    good.update(world_from_camera=np.eye(4).tolist(), position_error_m=0.01, rotation_error_deg=0.2, inliers=30)
    good.update(places_found=1, places_tried=1)
    path = tmp_path / "poses.jsonl"
    for broken, problem in [
        ({k: v for k, v in good.items() if k != "world_from_camera"}, "world_from_camera is not a finite 4x4 pose"),
        ({**good, "world_from_camera": [[math.nan] * 4] * 4}, "world_from_camera is not a finite 4x4 pose"),
        ({**good, "position_error_m": None}, "position_error_m is not a number >= 0"),
        ({**good, "success": "yes"}, "success is not true or false"),
        ({**good, "timings_ms": {"total": "fast"}}, "timings_ms is not a mapping of numbers"),
        ({k: v for k, v in good.items() if k != "inliers"}, "inliers is missing"),
        ([1, 2], "not a JSON object (list)"),
    ]:
        path.write_text(json.dumps(good | {"name": "b.png"}) + "\n" + json.dumps(broken) + "\n")
        with pytest.raises(ValueError, match=rf"poses.jsonl:2: not a hierloc pose record \((localized, but )?{re.escape(problem)}\)"):
            read_done(path, truth=True, required=("inliers", "places_found", "places_tried"))
    path.write_text(json.dumps(good) + "\n")
    assert read_done(path, truth=True, required=("inliers",)) == [good]
    for argv in (
        ["evaluate", "--map", "m", "--images", "i", "--queries", "q", "--gt", "g", "--out", "o", "--thresholds", "nan"],
        ["evaluate", "--map", "m", "--images", "i", "--queries", "q", "--gt", "g", "--out", "o", "--thresholds", "0.1", "inf"],
        ["serve", "--map", "m", "--camera", CAMERA, "--source", "s", "--out", "o", "--rate", "nan"],
        ["replay", "--map", "m", "--images", "i", "--camera", CAMERA, "--out", "o", "--budget=-inf"],
    ):
        with pytest.raises(SystemExit) as exit_:
            hierloc_main(argv)
        assert exit_.value.code == 2 and "invalid finite number value" in capsys.readouterr().err
    (tmp_path / "drop").mkdir()
    argv = [
        "serve",
        "--map",
        str(tmp_path / "map"),
        "--camera",
        CAMERA,
        "--watch",
        str(tmp_path / "drop"),
        "--out",
        str(tmp_path / "o.jsonl"),
    ]
    assert hierloc_main([*argv, "--poll", "0"]) == 2  # the drop folder's polling interval
    assert "--poll must be > 0" in capsys.readouterr().err
    assert _serve(tmp_path, "--out", str(tmp_path / "o.jsonl"), "--poll", "0.5") == 2  # a played folder is not polled
    assert "serve from a played recording: --poll does nothing here; refused" in capsys.readouterr().err
    assert _serve(tmp_path, "--out", str(tmp_path / "o.jsonl"), "--max-frames", "-1") == 2
    assert "--max-frames must be >= 0" in capsys.readouterr().err


def test_item10_evaluate_refuses_nan_thresholds_from_the_python_api(saved, tmp_path):
    from hierloc.eval.evaluate import evaluate

    _, path = saved
    (tmp_path / "images").mkdir()
    with pytest.raises(ValueError, match="--thresholds must be a finite number, got nan"):
        evaluate(path, tmp_path / "images", [], {}, tmp_path / "out", thresholds=[0.1, float("nan")])


# --- decided and documented --------------------------------------------------------------------------
def test_sighup_during_start_up_is_deferred_not_fatal(monkeypatch):
    started = {}

    class _Started:
        reload_requested = False

        def install_signal_handlers(self):
            started["handlers"] = True

        def run(self, *args):
            return 0

    def start(args):
        os.kill(os.getpid(), signal.SIGHUP)  # while the map "loads": the default action would end the process
        started["service"] = _Started()
        return started["service"]

    previous = signal.getsignal(signal.SIGHUP)
    monkeypatch.setattr(service_module, "_start_service", start)
    try:
        assert service_module.serve(SimpleNamespace(poll=0.02, max_frames=0, idle_exit=0.0)) == 0  # still alive
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert started["handlers"] and started["service"].reload_requested  # the reload runs once serving starts


def test_image_names_outside_the_image_folder_refused_in_colmap_and_kapture(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    (model / "cameras.txt").write_text("1 PINHOLE 64 48 50 50 32 24\n")
    (model / "points3D.txt").write_text("")
    (tmp_path / "images").mkdir()
    for name in ("../secret.png", "/etc/hostname", "a/../../b.png"):
        (model / "images.txt").write_text(f"1 1 0 0 0 0 0 0 1 {name}\n\n")
        with pytest.raises(ValueError, match="not a relative path inside --images"):
            build_map_from_colmap(model, tmp_path / "images")
    sensors = tmp_path / "k" / "sensors"
    sensors.mkdir(parents=True)
    (sensors / "sensors.txt").write_text("cam, cam, camera, PINHOLE, 64, 48, 50, 50, 32, 24\n")
    (sensors / "trajectories.txt").write_text(f"0, cam, {IDENTITY.replace(' ', ', ')}\n")
    (sensors / "records_camera.txt").write_text("0, cam, ../../outside.png\n")
    with pytest.raises(KaptureError, match=r"records_camera.txt:1: .*not a relative path inside records_data"):
        read_kapture(tmp_path / "k")


def test_empty_query_list_is_an_error(saved, tmp_path, capsys):
    _, path = saved
    (tmp_path / "images").mkdir()
    (tmp_path / "q.txt").write_text("# no queries\n")
    args = ["replay", "--map", str(path), "--images", str(tmp_path / "images"), "--queries", str(tmp_path / "q.txt")]
    assert hierloc_main([*args, "--prior", "all", "--out", str(tmp_path / "p.jsonl")]) == 2
    assert "no queries; nothing to localize" in capsys.readouterr().err


def test_uint16_images_are_scaled_not_clipped_and_bad_images_named():
    ramp = np.array([[0, 257, 32768, 65535]], np.uint16)
    np.testing.assert_array_equal(inputs.query_image(ramp), [[0, 1, 128, 255]])
    reference = np.array([[0, 1000, 40000, 65535]], np.uint16)
    ok, png = cv2.imencode(".png", reference)
    decoded = cv2.imdecode(png, cv2.IMREAD_GRAYSCALE)  # what OpenCV does with a 16-bit file
    assert np.abs(inputs.query_image(reference).astype(int) - decoded.astype(int)).max() <= 1
    np.testing.assert_array_equal(inputs.query_image(np.array([[0.0, 0.5, 1.0]])), [[0, 127, 255]])
    for image, problem in [
        (None, "image is None"),
        ([[1, 2]], "must be a numpy array"),
        (np.zeros((0, 4), np.uint8), "image is empty"),
        (np.zeros((4, 4, 2), np.uint8), "gray .*BGR or BGRA"),
        (np.array([[np.nan]]), "NaN"),
        (np.zeros((4, 4), bool), "depth bool"),
        (np.zeros((100, 100), np.uint8), "more than features.max_image_pixels"),
    ]:
        with pytest.raises(ValueError, match=problem):
            inputs.query_image(image, max_pixels=5000)


def test_latest_output_still_replaces_its_own_file(tmp_path):
    latest = LatestOutput(tmp_path / "latest.json")
    latest.send(b'{"schema": 1, "frame": 0}\n')
    latest.send(b'{"schema": 1, "frame": 1}\n')
    assert json.loads((tmp_path / "latest.json").read_text())["frame"] == 1
    assert inputs.is_pose_record_file(tmp_path / "latest.json")
