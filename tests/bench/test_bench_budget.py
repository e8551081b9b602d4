"""The device profile written by calibrate round-trips through the profile loader; calibrate,
replay --budget and the budget report on a small real dataset (CLI smoke tests, no timing)."""

import dataclasses
import json
import time

import pytest

from hierloc.bench import main as bench_main
from hierloc.cli.main import main as hierloc_main
from hierloc.config import ProfileError, load_device, load_profile
from hierloc.tools.calibrate import DEFAULT_GRID, DEFAULT_TRACKING_RUNGS, FLOW_RUNG, _fit, write_device_file


def test_device_table_round_trips_through_the_loader(tmp_path):
    from helpers import device

    table = device()
    path = tmp_path / "board.yaml"
    write_device_file(path, table, "hierloc calibrate ...")
    loaded = load_device(path)
    assert loaded == table and dataclasses.asdict(loaded) == dataclasses.asdict(table)
    assert "--device THIS_FILE" in path.read_text()
    text = path.read_text().replace("recall: 0.8", "recall: 2.0")
    path.write_text(text)
    with pytest.raises(ProfileError, match=r"board\.yaml: settings\[1\]\.recall"):
        load_device(path)
    path.write_text(text.replace("recall: 2.0", "recal: 0.8"))
    with pytest.raises(ProfileError, match="unknown key"):
        load_device(path)


def test_shipped_x86_profile_loads_with_a_governor_ladder():
    from hierloc.localize.governor import Governor

    profile = load_profile("x86-2core")
    device = load_device(profile.governor.device)
    assert not device.reference_only and len(device.settings) >= 5
    governor = Governor(profile.replace(governor={"enabled": True, "frame_budget_ms": 100.0}))
    recalls = [s.recall for s in governor.settings[: governor.num_regular]]  # then the overlap twins, in the same order
    assert recalls == sorted(recalls, reverse=True)


def test_fit_non_negative_exact_values():
    import numpy as np

    x = np.arange(20, dtype=float)
    assert _fit([np.ones(20), x], 3.0 + 2.0 * x) == pytest.approx([3.0, 2.0])
    # spikes (a busy machine) do not move a median fit
    spiky = 3.0 + 2.0 * x
    spiky[::7] += 500.0
    assert _fit([np.ones(20), x], spiky) == pytest.approx([3.0, 2.0], abs=0.05)
    # a negative slope is not a cost: the term is dropped and the rest refitted (the median)
    assert _fit([np.ones(20), x], 10.0 - 0.1 * x) == pytest.approx([9.05, 0.0], abs=0.06)
    assert _fit([np.ones(0)], np.zeros(0)) == [0.0]


@pytest.fixture(scope="module")
def templering(dataset, tmp_path_factory):
    root = dataset("templering")
    out = tmp_path_factory.mktemp("budget") / "map"
    assert hierloc_main(["map", "build", "--colmap", str(root / "map"), "--images", str(root / "images"), "--out", str(out)]) == 0
    return root, out


def dataset_args(root, map_dir) -> list[str]:
    """The map / images / queries / gt flags every verb here takes."""
    return [
        "--map",
        str(map_dir),
        "--images",
        str(root / "images"),
        "--queries",
        str(root / "queries_with_intrinsics.txt"),
        "--gt",
        str(root / "queries_gt.txt"),
    ]


def test_calibrate_then_replay_with_budget(templering, tmp_path, capsys):
    root, map_dir = templering
    data = dataset_args(root, map_dir)
    device_path = tmp_path / "devices" / "here.yaml"
    argv = ["calibrate", *data, "--threshold", "0.002", "--frames", "2", "--stream-frames", "4", "--flow-rung"]
    argv += ["--out", str(device_path), "--name", "x86-test"]
    assert hierloc_main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    d = load_device(device_path)
    assert d.name == "x86-test" and len(d.settings) == len(DEFAULT_GRID)  # default: the file's stem
    assert report["device"] == dataclasses.asdict(d)
    # the fit may put the features' cost on any of its terms (two frames, a busy machine): the
    # model's cost of a 640x480 frame with 1,000 keypoints must be positive
    assert d.network_ms > 0 and d.features_base_ms + 0.3072 * d.features_per_mpixel_ms + d.features_per_kkeypoint_ms > 0
    assert all(0 <= s.recall <= 1 and s.keypoints > 0 for s in d.settings)
    rungs = (*DEFAULT_TRACKING_RUNGS, FLOW_RUNG)  # --flow-rung: the optical-flow rung too, last
    assert [(r.max_keypoints, r.resize_max) for r in d.tracking_rungs] == [(k, px) for k, px, *_ in rungs]
    assert [r.kind for r in d.tracking_rungs] == [(*rung, "features")[3] for rung in rungs] and d.tracking_rungs[-1].kind == "flow"
    assert all(r.kind == "features" for r in d.tracking_rungs[:-1])

    out, rep = tmp_path / "poses.jsonl", tmp_path / "report.json"
    args = ["replay", *data, "--budget", "40", "--device", str(device_path), "--out", str(out), "--report", str(rep)]
    assert hierloc_main(args) == 0
    report = json.loads(rep.read_text())
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert report["budget_ms"] == 40.0 and 0.0 <= report["over_budget_fraction"] <= 1.0
    assert report["over_budget_fraction"] == sum(r["timings_ms"]["total"] > 40.0 for r in lines) / len(lines)
    assert sum(run["frames"] for run in report["settings_over_time"]) == len(lines) == 24
    knobs = {tuple(s.knobs()) for s in d.settings}
    for line in lines:
        assert tuple(line["setting"].values()) in knobs and "total" in line["timings_ms"]


@pytest.mark.parametrize(
    "value, message",
    [("-5", "--budget must be > 0"), ("0", "--budget must be > 0"), ("nan", "invalid finite number"), ("inf", "invalid finite number")],
)
def test_budget_flag_is_validated_before_any_work(tmp_path, capsys, value, message):
    """Checked before the map is read: no map needed (the one named does not exist)."""
    args = ["replay", "--map", str(tmp_path / "no-map"), "--images", str(tmp_path), "--camera", "PINHOLE 64 48 50 50 32 24"]
    try:
        status = hierloc_main([*args, "--budget", value, "--out", str(tmp_path / "p.jsonl")])
    except SystemExit as stop:  # argparse's refusal of a number that is not finite
        status = stop.code
    assert status == 2 and message in capsys.readouterr().err


def test_serve_with_budget_records_settings(templering, tmp_path):
    import shutil

    root, map_dir = templering
    first = (root / "queries_with_intrinsics.txt").read_text().split("\n")[0].split()
    name, camera = first[0], " ".join(first[1:])
    watch = tmp_path / "incoming"
    watch.mkdir()
    for i in range(3):
        shutil.copy(root / "images" / name, watch / f"frame{i}.png")
    out = tmp_path / "poses.jsonl"
    status = hierloc_main(
        [
            "serve",
            "--map",
            str(map_dir),
            "--camera",
            camera,
            "--watch",
            str(watch),
            "--out",
            str(out),
            "--budget",
            "50",
            "--profile",
            "x86-2core",
            "--max-frames",
            "3",
            "--idle-exit",
            "1",
        ]
    )
    assert status == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    knobs = {tuple(s.knobs()) for s in load_device("x86-2core").settings}
    assert len(lines) == 3
    for line in lines:
        assert tuple(line["setting"].values()) in knobs and line["timings_ms"]["total"] > 0


def test_budget_report_and_plot(templering, tmp_path, capsys):
    root, map_dir = templering
    out = tmp_path / "budget.json"
    assert (
        bench_main(
            [
                "budget",
                *dataset_args(root, map_dir),
                "--threshold",
                "0.002",
                "--frames",
                "22",
                "--budgets",
                "100000",
                "1",
                "--profile",
                "x86-2core",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    runs = {r["run"]: r for r in report["runs"]}
    assert set(runs) == {"unconstrained", "100000 ms", "1 ms"} and all(r["frames"] == 22 for r in runs.values())
    assert runs["100000 ms"]["over_budget_fraction_after_warm_up"] == 0.0
    assert runs["1 ms"]["over_budget_fraction_after_warm_up"] == 1.0  # nothing runs in 1 ms
    assert runs["unconstrained"]["recall_kept"] == 1.0
    # with no room, the governor runs the cheapest setting of the ladder
    import ast

    smallest = min(s.resize_max for s in load_device("x86-2core").settings)
    used = [ast.literal_eval(key) for key in runs["1 ms"]["settings_used"]]
    assert used and all(knobs[2] == smallest for knobs in used)
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert "matplotlib is not installed" in report["plot"]
    else:
        assert (tmp_path / "budget.png").stat().st_size > 0


def test_budget_stream_with_a_device_model_reports_tracked_frames_and_rungs(templering, tmp_path, capsys):
    """``budget --stream --device``: every run a tracker; the governed one plans with the device file
    given, its tracked frames at the rungs it holds; recall at more thresholds; bad shares refused."""
    root, map_dir = templering
    out = tmp_path / "stream.json"
    argv = ["budget", *dataset_args(root, map_dir), "--threshold", "0.002", "--recall-at", "0.004", "--frames", "22"]
    argv += ["--stream", "--device", "x86-2core", "--fractions", "0.5", "--rate", "20"]
    argv += ["--plot", str(tmp_path / "b.png"), "--out", str(out)]
    started = time.perf_counter()
    assert bench_main(argv) == 0
    report = json.loads(out.read_text())
    assert report["mode"] == "stream" and report["device"] == "x86-2core"
    # --rate 20: each run a 20 Hz camera, the pilot's 25 frames and the 22 measured ones at least 50 ms apart
    assert report["rate_hz"] == 20.0 and 0.0 <= report["late_start_share"] <= 1.0
    assert time.perf_counter() - started >= (25 - 1 + 22 - 1) * 0.05
    runs = {r["run"]: r for r in report["runs"]}
    assert set(runs) == {"unconstrained", "50% of p50"}
    governed = runs["50% of p50"]
    assert set(governed["recall_at"]) == {"0.002", "0.004"} and governed["recall_at"]["0.002"] == governed["recall"]
    frames = report["per_frame"]["50% of p50"]
    tracked = [row for row in frames if row[3]]
    assert governed["tracked_share"] == pytest.approx(len(tracked) / len(frames), abs=1e-4)
    # relocalizations with the network off the critical path: only where a budget is (no governor, no such frame)
    assert 0 <= governed["background_share"] <= 1 - governed["tracked_share"] and runs["unconstrained"]["background_share"] == 0
    # second guided passes skipped for the budget: only where a budget is, and only on tracked frames
    assert (
        0 <= governed["second_pass_skipped_share"] <= governed["tracked_share"] and runs["unconstrained"]["second_pass_skipped_share"] == 0
    )
    # a frame that began tracked names the calibrated rung it ran (the shipped model has them; one
    # that then relocalized too), a frame that ran the hierarchy from the start none
    shipped = load_device("x86-2core").tracking_rungs
    rungs = {(r.max_keypoints, r.resize_max, r.search_radius_px, r.kind) for r in shipped}
    began_tracked = [row for row in frames if row[4] is not None]
    assert all(row[4] is not None for row in tracked) and all(tuple(row[4]) in rungs for row in began_tracked)
    assert sum(governed["tracking_rungs_used"].values()) == len(began_tracked) >= len(tracked)
    assert runs["unconstrained"]["tracking_rungs_used"] == {} and runs["unconstrained"]["over_budget_fraction"] is None
    over = sum(row[0] > row[1] for row in frames) / len(frames)
    assert governed["over_budget_fraction"] == pytest.approx(over, abs=1e-4)
    # every run a tracker: its background checks counted by what decided them
    for run in runs.values():
        checks = run["background_checks"]
        assert set(checks) == {"by_first_pass", "by_network"} and all(isinstance(v, int) and v >= 0 for v in checks.values())
    capsys.readouterr()
    assert bench_main(argv[:-2] + ["--budgets", "50"]) != 0
    assert "--budgets and --fractions exclude each other" in capsys.readouterr().err
    assert bench_main([a if a != "0.5" else "-1" for a in argv]) != 0
    assert "--fractions must be > 0" in capsys.readouterr().err


def test_the_pacer_starts_each_runs_frames_at_its_camera_time_phase_shifted():
    """``budget --rate``: frame f of the run at position p starts at start + (f + p / runs) / rate; a frame
    due while the one before still runs starts at once and is counted late; rate 0 never waits."""
    from hierloc.bench.budget import Pacer

    now, slept = [100.0], []

    def sleep(seconds):
        slept.append(round(seconds, 6))
        now[0] += seconds

    pacer = Pacer(10.0, 2, clock=lambda: now[0], sleep=sleep)  # 100 ms a frame, two runs 50 ms apart
    pacer.wait(0, 0)  # the clock starts here
    now[0] += 0.020  # run 0's frame took 20 ms
    pacer.wait(0, 1)  # due at 50 ms: sleeps 30
    now[0] += 0.080  # run 1's frame took 80 ms: now 130 ms, past frame 1 of run 0 (100 ms)
    pacer.wait(1, 0)
    pacer.wait(1, 1)  # due at 150 ms: sleeps 20
    assert slept == [0.03, 0.02]
    assert pacer.frames == 4 and pacer.late == 1 and pacer.late_share == 0.25
    idle = Pacer(0.0, 2, clock=lambda: now[0], sleep=sleep)
    idle.wait(5, 1)
    assert slept == [0.03, 0.02] and idle.late_share is None


def test_budget_rate_is_validated(templering, tmp_path, capsys):
    root, map_dir = templering
    argv = ["budget", *dataset_args(root, map_dir), "--threshold", "0.002", "--rate", "-1", "--out", str(tmp_path / "b.json")]
    assert bench_main(argv) == 2
    assert "--rate must be >= 0" in capsys.readouterr().err
