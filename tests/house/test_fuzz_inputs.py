"""Fuzz the input surfaces of issue 23: calibration files, query lists and ground-truth files,
COLMAP text models and output specs. Byte flips, truncations, token swaps for hostile values,
duplicated and dropped lines, structured YAML mutations; a few hundred cases each, seeded (a
failure names its case and reproduces).

The contract: a clean error of the reader's own type naming the file (or the spec), or a result
that holds every invariant the rest of hierloc relies on (cameras that pass the one camera check,
unique names and ids, finite poses, outputs that deliver); never another exception, never a hang."""

from __future__ import annotations

import json
import random
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml
from helpers import mutate_bytes, small_map

from hierloc.formats import inputs
from hierloc.formats.colmap import ColmapError, ColmapImage, ColmapModel, ColmapPoint3D, read_model, write_model
from hierloc.formats.queries import load_dataset_queries, load_queries_gt
from hierloc.geometry import Camera
from hierloc.serve.service import check_serve_arguments
from hierloc.serve.sources import SourceError, load_calibration
from hierloc.stream.outputs import OutputError, open_output

CASES = 250
TOKENS = [
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e308",
    "-1e308",
    "1e-400",
    "99999999999999999999999",
    "0x10",
    "true",
    "null",
    "~",
    "",
    "[",
    "{",
    "}",
    "#",
    "&a",
    "*a",
    "!!python/object/apply:os.system",
    "../../etc/passwd",
    "/etc/hostname",
    "é",
    "\t",
    "'",
    '"',
    "a.png",
    "PINHOLE",
    "FISHEYE",
    "1",
    "640",
]


def _mutate_lines(rng: random.Random, text: str) -> str:
    """A line-level change: a token swapped for a hostile one, a line repeated, dropped or swapped."""
    lines = text.splitlines() or [""]
    index = rng.randrange(len(lines))
    action = rng.randrange(5)
    if action <= 1:  # the most telling: one value replaced
        tokens = lines[index].replace(",", " , ").split(" ")
        spots = [i for i, t in enumerate(tokens) if t.strip() and t != ","] or [0]
        tokens[rng.choice(spots)] = rng.choice(TOKENS)
        lines[index] = " ".join(tokens).replace(" , ", ",")
    elif action == 2:
        lines.insert(rng.randrange(len(lines) + 1), lines[index])  # a duplicate
    elif action == 3:
        del lines[index]
    else:
        other = rng.randrange(len(lines))
        lines[index], lines[other] = lines[other], lines[index]
    return "\n".join(lines) + "\n"


def _mutate(rng: random.Random, text: str) -> bytes:
    kind = rng.random()
    if kind < 0.55:
        return _mutate_lines(rng, text).encode()
    if kind < 0.85:
        return mutate_bytes(rng, text.encode())
    return rng.choice([b"\xef\xbb\xbf" + text.encode(), b"\x89PNG\r\n\x1a\n" + bytes(40), b"", b"[" * 3000, text.encode() * 3])


def _assert_clean(error: Exception, path, case: int, data: bytes) -> None:
    assert str(path) in str(error), f"case {case}: the error does not name the file: {error}\n{data[:200]!r}"
    assert len(str(error)) < 1500, f"case {case}: a message of {len(str(error))} characters"


# --- calibration files ---------------------------------------------------------------------------
def _calibration_texts(tmp_path) -> list[str]:
    storage = cv2.FileStorage(str(tmp_path / "cv.yaml"), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 640)
    storage.write("image_height", 480)
    storage.write("camera_matrix", np.array([[525.0, 0, 319.5], [0, 526.0, 239.5], [0, 0, 1]]))
    storage.write("distortion_coefficients", np.array([[0.1, -0.2, 0.001, 0.002, 0.0]]))
    storage.release()
    ros = (
        "image_width: 640\nimage_height: 480\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [525.0, 0, 319.5, 0, 526.0, 239.5, 0, 0, 1]\ndistortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0.001, 0.002, 0]\n"
    )
    return [(tmp_path / "cv.yaml").read_text(), ros]


def _mutate_tree(rng: random.Random, tree: dict) -> dict:
    key = rng.choice(sorted(tree))
    value = rng.choice([None, True, -1, 0, 2**70, 1e308, float("nan"), "640", "", [], {}, [1, "a"], {"rows": 3}, [[1, 2], [3]]])
    if isinstance(tree[key], dict) and rng.random() < 0.5:
        tree[key][rng.choice(sorted(tree[key]))] = value
    elif rng.random() < 0.2:
        del tree[key]
    else:
        tree[key] = value
    return tree


def test_fuzz_calibration_files(tmp_path):
    texts = _calibration_texts(tmp_path)
    expected = Camera("OPENCV", 640, 480, (525.0, 526.0, 320.0, 240.0, 0.1, -0.2, 0.001, 0.002))
    rng = random.Random(2312)
    started = time.perf_counter()
    outcomes = {"refused": 0, "read": 0, "same": 0}
    for case in range(CASES):
        text = rng.choice(texts)
        if rng.random() < 0.25:
            data = yaml.safe_dump(_mutate_tree(rng, yaml.safe_load(texts[1]))).encode()
        else:
            data = _mutate(rng, text)
        path = tmp_path / "c.yaml"
        path.write_bytes(data)
        try:
            camera = load_calibration(path)
        except SourceError as error:
            outcomes["refused"] += 1
            _assert_clean(error, path, case, data)
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(error).__name__} instead of SourceError: {error!r:.300}\n{data[:300]!r}")
        else:
            outcomes["read"] += 1
            inputs.check_camera(camera, f"case {case}")  # the one camera check holds for every camera read
            assert camera.model in ("PINHOLE", "OPENCV") and np.isfinite(camera.params).all(), f"case {case}"
            outcomes["same"] += camera == expected
    assert time.perf_counter() - started < 60
    assert outcomes["refused"] > CASES // 3 and outcomes["same"] > 0, outcomes


# --- query lists and ground truth ------------------------------------------------------------------
def _query_texts(rng: random.Random) -> tuple[str, str]:
    queries, truth = ["# name MODEL W H params"], ["# name qw qx qy qz tx ty tz"]
    for i in range(8):
        queries.append(f"q{i}.png PINHOLE 640 480 {500 + i} {501 + i} {320 + i * 0.5} {240 - i}")
        q = np.array([rng.uniform(-1, 1) for _ in range(4)])
        truth.append(f"q{i}.png " + " ".join(repr(float(v)) for v in (*q / np.linalg.norm(q), i, -i, 2.0 * i)))
    return "\n".join(queries) + "\n", "\n".join(truth) + "\n"


def test_fuzz_query_lists_and_ground_truth(tmp_path):
    rng = random.Random(23)
    query_text, truth_text = _query_texts(rng)
    started = time.perf_counter()
    outcomes = {"refused": 0, "read": 0}
    for case in range(CASES):
        ground_truth = case % 2 == 1
        data = _mutate(rng, truth_text if ground_truth else query_text)
        path = tmp_path / ("gt.txt" if ground_truth else "q.txt")
        path.write_bytes(data)
        try:
            result = load_queries_gt(path) if ground_truth else load_dataset_queries(path)
        except ColmapError as error:
            outcomes["refused"] += 1
            _assert_clean(error, path, case, data)
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(error).__name__} instead of ColmapError: {error!r:.300}\n{data[:300]!r}")
        else:
            outcomes["read"] += 1
            lines = [line for line in data.decode("utf-8-sig").splitlines() if line.strip() and not line.strip().startswith("#")]
            assert len(result) == len(lines), f"case {case}: {len(lines)} lines, {len(result)} entries (a duplicate won?)"
            if ground_truth:
                for pose in result.values():
                    assert np.isfinite(pose).all() and np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6), f"case {case}"
            else:
                assert len({name for name, _ in result}) == len(result), f"case {case}"
                for name, camera in result:
                    inputs.check_camera(camera, f"case {case} {name}")
    assert time.perf_counter() - started < 60
    assert outcomes["refused"] > CASES // 4 and outcomes["read"] > 0, outcomes


# --- COLMAP text models ----------------------------------------------------------------------------
def _model() -> ColmapModel:
    cameras = {
        1: Camera("PINHOLE", 640, 480, (500.0, 501.0, 320.5, 240.5)),
        2: Camera("SIMPLE_RADIAL", 320, 240, (250.0, 160.0, 120.0, 0.01)),
    }
    images, points = {}, {}
    for i in range(1, 5):
        xys = np.array([[10.0 * i, 20.0], [30.0, 40.0 * i], [50.5, 60.25]])
        images[i] = ColmapImage(i, np.array([1.0, 0, 0, 0]), np.array([0.1 * i, 0, 0]), 1 + i % 2, f"img{i}.png", xys, np.array([i, -1, 5]))
    for p in range(1, 6):
        observers = [i for i in images if p in images[i].point3D_ids] or [1]
        points[p] = ColmapPoint3D(
            p, np.array([p, 0.5, 3.0]), np.array([1, 2, 3], np.uint8), 0.5, np.array(observers), np.zeros(len(observers), int)
        )
    return ColmapModel(cameras, images, points)


def test_fuzz_colmap_text_models(tmp_path):
    base = tmp_path / "base"
    write_model(_model(), base, ".txt")
    files = ["cameras.txt", "images.txt", "points3D.txt"]
    texts = {name: (base / name).read_text() for name in files}
    rng = random.Random(2023)
    started = time.perf_counter()
    outcomes = {"refused": 0, "read": 0}
    folder = tmp_path / "model"
    folder.mkdir()
    for case in range(CASES):
        for name in files:
            (folder / name).write_text(texts[name])
        name = rng.choice(files)
        data = _mutate(rng, texts[name])
        (folder / name).write_bytes(data)
        try:
            model = read_model(folder)
        except ColmapError as error:
            outcomes["refused"] += 1
            _assert_clean(error, folder, case, data)
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(error).__name__} instead of ColmapError ({name}): {error!r:.300}\n{data[:300]!r}")
        else:
            outcomes["read"] += 1
            for camera_id, camera in model.cameras.items():
                inputs.check_camera(camera, f"case {case} camera {camera_id}")
            names = [image.name for image in model.images.values()]
            assert len(set(names)) == len(names), f"case {case}: duplicate image names read"
            for image in model.images.values():
                assert image.camera_id in model.cameras and np.isfinite(image.camera_from_world).all(), f"case {case}"
            for point in model.points3D.values():
                assert np.isfinite(point.xyz).all() and np.isin(point.image_ids, list(model.images)).all(), f"case {case}"
            if name == "images.txt":  # every image line pair became an image: none silently replaced another
                headers = [line for line in data.decode("utf-8-sig").splitlines() if line.strip() and not line.startswith("#")]
                assert len(model.images) <= len(headers), f"case {case}"
    assert time.perf_counter() - started < 60
    assert outcomes["refused"] > CASES // 4 and outcomes["read"] > 0, outcomes


# --- output specs ----------------------------------------------------------------------------------
def _serve_args(tmp_path, latest) -> SimpleNamespace:
    return SimpleNamespace(
        poll=0.02,
        idle_exit=0.0,
        max_frames=0,
        rate=0.0,
        budget=None,
        latest=latest,
        map=str(tmp_path / "map"),
        calibration=None,
        watch=None,
        done=None,
    )


def test_fuzz_output_specs(tmp_path):
    small_map(seed=1).save(tmp_path / "map")
    (tmp_path / "a_folder").mkdir()
    (tmp_path / "foreign.txt").write_text("not a record\n")
    (tmp_path / "link.jsonl").symlink_to("a.jsonl")
    paths = [
        "a.jsonl",
        "a.jsonl",
        "link.jsonl",
        "b.jsonl",
        "a_folder",
        "deep/er/c.jsonl",
        "map/poses.jsonl",
        "map",
        "foreign.txt",
        "s" * 150,
        "sock",
        "missing/sock",
        "",
    ]
    kinds = ["jsonl:", "unix:", "udp:", "stdout", "latest", "bogus:", "jsonl", ":"]
    hosts = ["127.0.0.1:5005", "[::1]:5006", "localhost:5007", "8.8.8.8:53", "127.0.0.1:0", "127.0.0.1:70000", "127.0.0.1:x", ":5005"]
    rng = random.Random(1723)
    started = time.perf_counter()
    outcomes = {"refused": 0, "accepted": 0}
    record = json.dumps({"schema": 1, "frame": 0, "name": "x"}).encode() + b"\n"
    for case in range(CASES // 2):
        for leftover in ("a.jsonl", "b.jsonl", "deep/er/c.jsonl", "latest.json"):
            (tmp_path / leftover).unlink(missing_ok=True)
        specs, latest = [], None
        for _ in range(rng.randint(1, 3)):
            kind = rng.choice(kinds)
            if kind == "latest":
                latest = str(tmp_path / rng.choice([*paths, "latest.json"]))
            elif kind == "udp:":
                specs.append(kind + rng.choice(hosts))
            elif kind == "stdout":
                specs.append(kind)
            else:
                specs.append(kind + str(tmp_path / rng.choice(paths)))
        outputs = []
        try:
            check_serve_arguments(_serve_args(tmp_path, latest), specs)
            for spec in specs:
                outputs.append(open_output(spec))
        except (OutputError, ValueError) as error:
            outcomes["refused"] += 1
            assert len(str(error)) < 1000 and ("--" in str(error) or ":" in str(error)), f"case {case}: {error}"
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(error).__name__} for {specs} latest={latest}: {error!r:.300}")
        else:
            outcomes["accepted"] += 1
            files = [o.path for o in outputs if o.path is not None] + ([tmp_path / latest] if latest else [])
            identities = [inputs._identity(p) for p in files]
            assert len(set(identities)) == len(identities), f"case {case}: two outputs on one file: {specs} {latest}"
            for output in outputs:
                if repr(output) == "stdout":
                    continue  # pytest owns standard output
                output.open()
                output.send(record)  # never raises: delivered, or counted as lost
                assert output.sent + output.lost == 1, f"case {case}: {output!r}"
                if output.path is not None:
                    assert output.path.read_bytes().endswith(record), f"case {case}"
                output.close()
        finally:
            for output in outputs:
                output.close()
    assert time.perf_counter() - started < 60
    assert outcomes["refused"] > 10 and outcomes["accepted"] > 5, outcomes
