"""Faults and bad input, round three (issue 28): the new surfaces (bags, trajectories, SfM work
folders, executors, odometry, calibrate) never destroy a recording or pass a wrong map. Each test is
named after the case it holds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import BagWriter, small_map, texture

S = 10**9
TOPIC = "/cam/image_raw"
INFO = "/cam/camera_info"
K = [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]  # ROS pixel centres: hierloc's PINHOLE 64 48 50 50 32 24


def write_bag(path, frames=3, info=True, D=None, stamps=None, K_matrix=K):
    """A small ROS 1 bag: ``frames`` textured 64x48 images on TOPIC, with a camera_info each."""
    pytest.importorskip("rosbags", reason="the [ros] extra (rosbags) is not installed")
    writer = BagWriter(path, "ros1")
    stamps = stamps or [100 * S + i * S // 2 for i in range(frames)]
    for i, stamp in enumerate(stamps):
        if info:
            writer.camera_info(INFO, stamp, 64, 48, K_matrix, D=() if D is None else D)
        writer.image(TOPIC, stamp, texture(i), "mono8")
    writer.close()
    return path


@pytest.fixture
def bag_and_map(tmp_path):
    bag = write_bag(tmp_path / "run.bag")
    small_map().save(tmp_path / "map")
    return bag, tmp_path / "map"


# --- 1-3: outputs against inputs, one rule for every verb ----------------------------------------
@pytest.mark.parametrize("option", ["--out", "--out-tum", "--report", "--out-bag"])
def test_replay_bag_refuses_out_onto_the_bag(tmp_path, bag_and_map, run_hierloc, option):
    bag, map_path = bag_and_map
    before = bag.read_bytes()
    outputs = {"--out": tmp_path / "poses.jsonl"}
    outputs[option] = bag
    argv = [a for pair in outputs.items() for a in pair]
    status, _, stderr = run_hierloc("replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--prior", "all", *argv)
    assert status == 2 and f"{option} {bag}: the same file as --bag" in stderr and "Traceback" not in stderr
    assert bag.read_bytes() == before and not (tmp_path / "poses.jsonl").exists()


def test_replay_bag_refuses_outputs_onto_each_other_and_the_map(tmp_path, bag_and_map, run_hierloc):
    bag, map_path = bag_and_map
    out = tmp_path / "poses.jsonl"
    status, _, stderr = run_hierloc(
        "replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--out", out, "--out-tum", out, "--prior", "all"
    )
    assert status == 2 and "--out-tum" in stderr and "the same file as --out" in stderr
    status, _, stderr = run_hierloc(
        "replay", "--map", map_path, "--bag", bag, "--image-topic", TOPIC, "--out", map_path / "manifest.json", "--prior", "all"
    )
    assert status == 2 and "inside the hierloc map" in stderr
    ros2 = tmp_path / "ros2bag"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_text("x")
    status, _, stderr = run_hierloc("replay", "--map", map_path, "--bag", ros2, "--image-topic", TOPIC, "--out", ros2 / "p.jsonl")
    assert status == 2 and "inside --bag" in stderr and not (ros2 / "p.jsonl").exists()


def test_serve_refuses_jsonl_onto_the_bag(tmp_path, bag_and_map, run_hierloc):
    bag, map_path = bag_and_map
    before = bag.read_bytes()
    for argv in (["--out", bag], ["--output", f"jsonl:{bag}"], ["--out", tmp_path / "p.jsonl", "--odometry", f"unix:{bag}"]):
        status, _, stderr = run_hierloc("serve", "--map", map_path, "--prior", "all", "--source", f"bag:{bag}?topic={TOPIC}", "--rate", "0", *argv)
        assert status == 2 and "the same file as --source" in stderr and "Traceback" not in stderr, stderr
    assert bag.read_bytes() == before


def test_calibrate_refuses_out_onto_the_manifest_or_the_query_list(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    queries = tmp_path / "queries.txt"
    queries.write_text("x.png PINHOLE 64 48 50 50 32 24\n")
    manifest = (map_path / "manifest.json").read_bytes()
    common = ["calibrate", "--map", map_path, "--images", tmp_path, "--queries", queries]
    status, _, stderr = run_hierloc(*common, "--out", queries)
    assert status == 2 and "the same file as --queries" in stderr
    status, _, stderr = run_hierloc(*common, "--out", tmp_path / "d.yaml", "--report", map_path / "manifest.json")
    assert status == 2 and "inside the hierloc map" in stderr
    status, _, stderr = run_hierloc(*common, "--out", tmp_path / "d.yaml", "--report", tmp_path / "d.yaml")
    assert status == 2 and "--report" in stderr and "the same file as --out" in stderr
    assert queries.read_text() == "x.png PINHOLE 64 48 50 50 32 24\n" and (map_path / "manifest.json").read_bytes() == manifest


def test_calibrate_frames_out_of_range_names_the_bound(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    queries = tmp_path / "queries.txt"
    queries.write_text("x.png PINHOLE 64 48 50 50 32 24\n")
    for value, bound in (("-1", ">= 0"), ("1000000000", "<= 100000")):
        status, _, stderr = run_hierloc("calibrate", "--map", map_path, "--images", tmp_path, "--queries", queries, "--out", tmp_path / "d.yaml", "--frames", value)
        assert status == 2 and f"--frames must be {bound}" in stderr and "Traceback" not in stderr


def test_calibrate_refuses_query_names_outside_images(tmp_path, bag_and_map, run_hierloc):
    _, map_path = bag_and_map
    (tmp_path / "images").mkdir()
    queries = tmp_path / "queries.txt"
    queries.write_text("../secret.png PINHOLE 64 48 50 50 32 24\n")
    status, _, stderr = run_hierloc("calibrate", "--map", map_path, "--images", tmp_path / "images", "--queries", queries, "--out", tmp_path / "d.yaml")
    assert status == 2 and "not a relative path inside --images" in stderr
