"""The frame-budget governor: picks, before each frame, the most accurate setting predicted to fit.

A *setting* is one rung of the device profile's ladder (``device.settings``, written by
``hierloc calibrate``): N prior frames, ε, the query working resolution, the keypoint
budget, the places tried and the RANSAC iteration cap, with the recall and the frame quantities
(keypoints, points per place, matches, places tried) measured for it on the calibration data.

Before each frame the governor predicts each stage's cost of every candidate from the device's
cost model (:class:`hierloc.config.DeviceConfig`):

* front: the ``features`` stage (``features_base_ms + features_per_mpixel_ms * Mpx +
  features_per_kkeypoint_ms * kkeypoints``) beside the network
  (their max when the localizer runs them concurrently, else their sum; features alone for a setting
  with ``prior_overlap``, where the network runs beside the whole frame);
* clustering; per place tried, matching (``base + per_mpair * keypoints * points / 1e6`` at the
  nearest calibrated ε) and PnP (``base + per_mmatch_iteration * matches * iterations / 1e6``);

then multiplies each stage by the median of its recent measured/predicted ratios (the robot may
be hot, busy or slower than when it was calibrated), and the frame by the ``tail_quantile`` of the
recent frame ratios (so the *tail* of the frame time fits, not only its median). The chosen
setting is the most accurate one (highest calibrated recall, then cheapest) predicted under
``target_fraction * budget``. Hysteresis: it steps down at once when the current setting no longer
fits; it climbs to a more accurate setting only after ``min_frames`` frames at the current one and
only when the richer one is predicted under ``recover_fraction * budget`` (< ``target_fraction``),
so a constant load never makes it flap.

A network slower than the budget fits no setting that waits for it: every setting then has a
twin with the prior overlap (the previous frame's prior frames, the network beside the whole frame,
:class:`hierloc.localize.priors.PriorStage`), chosen only when no setting with the frame's own network fits
(``allow_overlap``; a stream's tracker turns them off).

Within a frame (``governor.deadline``), the localizer asks :meth:`Governor.place_fits` before every
place after the first (stop when the next cannot fit) and :meth:`Governor.pose_iterations` for the
RANSAC cap that the time left allows.

A stream's tracked frame (:mod:`hierloc.stream.tracking`, ``begin_frame(tracking=True)``) has its own
cost model and its own measured ratios: no network (its prior frames are given), and guided
matching, which compares a keypoint with the place's points in its search window only
(``points * pi * stream.search_radius_px^2 / working pixels``, at the calibrated matching cost;
the measured ratios then correct that for the kernel). So the governor may afford a richer
setting on tracked frames than on the frames that run the network. A tracked frame extracts at the
stream's tracking rung (``stream.max_keypoints`` / ``stream.resize_max``, :func:`tracking_rung`),
and its model is that rung's.

With tracking rungs in the device model (``device.tracking_rungs``, measured by ``hierloc calibrate
--stream-frames``: keypoints, working size, guided window, and each one's tracked-frame stage p50s),
the governor chooses the tracked frame's rung instead (:class:`RungLadder`): the most accurate rung
(stream recall, then tracked share, then cheapest) whose tail prediction (the rung's measured stages times the tracked
frames' own measured/predicted ratios, times their tail factor) fits ``target_fraction * budget``,
with the same hysteresis as the settings (down at once, up only after ``min_frames`` frames and
under ``recover_fraction * budget``). The setting is then held on tracked frames (the one the
frames with the network chose: what a failed tracked frame relocalizes with). Without tracking
rungs, the profile's rung, as above.

A frame whose prior frames are given (``begin_frame(given_prior=True)``: a stream's relocalization
from the last background check's retrieved frames or the keyframes around its last pose, the network
off the critical path, :mod:`hierloc.stream.tracking`) is predicted without the network (its front is
its features), with the measured ratios of the frames with the network, and keeps its own place on
the ladder (its own index and hysteresis): a relocalization the network no longer slows down is not
held at the cheapest setting the frames with the network had to take. :meth:`Governor.network_fits`
says whether any setting that waits for the network fits the budget (the tracker's choice between
the network now and a prior that needs none).

The clock is injectable (``clock=``, seconds, monotonic), so decisions are tested without timing.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import statistics
import time
from collections import deque

import numpy as np

from ..config import DeviceConfig, GovernorSetting, Profile, ProfileError
from ..config import load_device as config_load_device
from .costs import CostModel, device_model, tracking_rung

log = logging.getLogger("hierloc")

COST_STAGES = ("front", "clustering", "matching", "pnp")  # the cost model's stages (front: network beside the features)
MIN_POSE_ITERATIONS = 50  # fewer P3P samples than this rarely find a pose at 30 % inliers

#: The paper's Jetson TX2 numbers (Sarlin et al. 2018, Tables 3 and 5): a labelled reference for
#: reports, never used as this device's model.
PAPER_TX2 = {
    "stages_ms": {"network": 55, "global_search": 2, "features": 77, "matching": 210, "pnp": 32, "total": 451},
    "num_prior_frames_ms": {5: 278, 10: 451, 20: 521},
    "epsilon_ms": {9.0: 206, 3.0: 451, 0.5: 910},
    "epsilon_recall_0.1m": {9.0: 0.329, 3.0: 0.385, 0.5: 0.386},
}


def step(predicted: np.ndarray, index: int, frames_at: int, config, budget_ms: float) -> tuple[int, str]:
    """The governor's choice over candidates ordered most accurate first: (new index, decision).
    Down at once when the current one no longer fits ``target_fraction * budget`` (the first that
    fits, else the cheapest); up to a more accurate one only after ``config.min_frames`` frames here
    and only when it is predicted under ``recover_fraction * budget`` (hysteresis)."""
    target, recover = config.target_fraction * budget_ms, config.recover_fraction * budget_ms
    if predicted[index] > target:
        fit = np.flatnonzero(predicted <= target)
        new = int(fit[0]) if len(fit) else int(np.argmin(predicted))
        if new == index:
            return index, ""
        return new, "down" if predicted[new] < predicted[index] else "switch"
    comfortable = np.flatnonzero(predicted <= recover)
    if len(comfortable) and comfortable[0] < index and frames_at >= config.min_frames:
        return int(comfortable[0]), "up"
    return index, ""


def tail_of(frame_ratios, quantile: float) -> float:
    """The tail factor of recent measured/predicted frame ratios (1 with fewer than four)."""
    if len(frame_ratios) < 4:
        return 1.0
    return min(max(_quantile(frame_ratios, quantile), 0.5), 4.0)


def _quantile(values, q: float) -> float:
    """``np.quantile(values, q)`` (its default, linear method, to the last bit) on a few dozen Python
    floats in ~1 us against numpy's ~25 (an array made from a deque each call; issue 31)."""
    ordered = sorted(values)
    at = (len(ordered) - 1) * q
    low = math.floor(at)
    a, b, t = ordered[low], ordered[min(low + 1, len(ordered) - 1)], at - low
    return float(b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t)  # numpy's lerp, both halves


class RungLadder:
    """The calibrated tracking rungs a tracked frame may run (``device.tracking_rungs``), most
    accurate first (stream recall, then tracked share, then predicted cost), each one's stages
    (``COST_STAGES``: its measured features, the device's clustering, its guided matching and PnP
    p50s). A rung's 0 is the profile's own (``features.max_keypoints`` / ``resize_max``, as
    ``hierloc calibrate`` measured it): a rung is its own size, not capped by the frame's setting
    (the setting of the frames with the network shrinks when the network is slow; a tracked frame
    has none). Rungs beyond the profile's limits are not candidates. A flow rung (``kind: flow``,
    :mod:`hierloc.stream.flow`) is ordered as any other: its features stage is the optical flow, its
    size and window those of the SIFT pass that refreshes its tracks."""

    def __init__(self, rungs, device: DeviceConfig, profile: Profile):
        limits = profile.features
        kept = [r for r in rungs if r.max_keypoints <= limits.max_keypoints and r.resize_max <= limits.resize_max]
        if limits.kind == "xfeat":  # fixed-size graphs: only rungs at the profile's size
            kept = [r for r in kept if r.resize_max in (0, limits.resize_max)]
        full_size = int(limits.resize_max)
        clustering = float(device.clustering_ms)
        # a flow frame clusters no places (its tracks carry their points)
        stages = [[r.features_ms, 0.0 if r.kind == "flow" else clustering, r.matching_ms, r.pnp_ms] for r in kept]
        # a failed tracked frame relocalizes (the network, the full features again, another search):
        # at equal recall, the rung that kept more frames tracked has the better worst frame
        order = sorted(range(len(kept)), key=lambda i: (-kept[i].recall, -kept[i].tracked_share, sum(stages[i])))
        self.rungs = [kept[i] for i in order]
        #: rungs x ``COST_STAGES`` (ms, before online correction)
        self.stages = np.array([stages[i] for i in order], dtype=np.float64).reshape(len(order), len(COST_STAGES))
        stream = profile.stream
        own = (int(stream.max_keypoints), int(stream.resize_max), float(stream.search_radius_px), stream.tracking)

        def distance(r):  # the profile's own rung, else its kind at the nearest working size
            size, own_size = r.resize_max or full_size, own[1] or full_size
            return (r.max_keypoints, r.resize_max, r.search_radius_px, r.kind) != own, r.kind != own[3], abs(np.log(size / own_size))

        self.index = int(min(range(len(self.rungs)), key=lambda i: distance(self.rungs[i]))) if self.rungs else 0
        self.frames_at = 0
        self.changes = 0

    def __len__(self) -> int:
        return len(self.rungs)

    @property
    def rung(self):
        return self.rungs[self.index]


class Governor:
    def __init__(
        self,
        profile: Profile,
        clock=time.perf_counter,
        device: DeviceConfig | None = None,
        with_network: bool = True,
        concurrent: bool | None = None,
    ):
        config = profile.governor
        self.config = config
        self.budget_ms = float(config.frame_budget_ms)
        self.clock = clock
        self.device = device or device_model(profile)
        concurrent = profile.localizer.concurrent if concurrent is None else concurrent
        self.model = CostModel(self.device, with_network, concurrent)
        # The profile's limits: buffers are sized for features.max_keypoints, the map was built at
        # features.resize_max; settings beyond them are not candidates.
        limits = profile.features
        settings = [s for s in self.device.settings if s.max_keypoints <= limits.max_keypoints and s.resize_max <= limits.resize_max]
        if not settings:
            raise ProfileError(
                f"device {self.device.name!r}: no setting within the profile's limits "
                f"(max_keypoints <= {limits.max_keypoints}, resize_max <= {limits.resize_max})"
            )
        sizes = sorted({int(s.resize_max) for s in settings} - {int(limits.resize_max)})
        if limits.kind == "xfeat" and sizes:
            raise ProfileError(
                f"profile {profile.name!r}: governor settings change resize_max to {sizes}, but XFeat runs "
                f"fixed-size graphs (models/xfeat_WxH.onnx, {limits.resize_max} px wide): with "
                f"features.kind: xfeat keep every governor setting at resize_max {limits.resize_max}"
            )
        base = [float(self.model.stages_ms(s).sum()) for s in settings]
        order = sorted(range(len(settings)), key=lambda i: (-settings[i].recall, base[i]))
        #: candidates, most accurate first; then each one's prior-overlap twin (below)
        self.settings: list[GovernorSetting] = [settings[i] for i in order]
        # A network slower than the budget fits no setting that waits for it: each setting without
        # the prior overlap gets a twin with it (frame k uses frame k-1's prior frames; the network
        # runs beside the whole frame), taken only when no setting with the frame's own network fits.
        self.num_regular = len(self.settings)
        if with_network and self.model.concurrent:
            known = {s.knobs() for s in self.settings if s.prior_overlap}
            twins = [dataclasses.replace(s, prior_overlap=True) for s in self.settings if not s.prior_overlap]
            self.settings += [t for t in twins if t.knobs() not in known]
        #: whether the overlap twins may be chosen (a stream's tracker turns them off: its tracked
        #: frames skip the network, so the previous frame's prior would be several frames old)
        self.allow_overlap = True
        self._overlap = np.array([s.prior_overlap for s in self.settings], dtype=bool)
        self._stage_model = np.array([self.model.stages_ms(s) for s in self.settings])  # settings x stages
        self.index = self._start_index(profile)
        #: the ladder position and frames there of each path: the frames with the network (and the
        #: tracked frames, which hold their setting) and the frames with a given prior (no network)
        self._positions = {"network": [self.index, 0], "given": [self.index, 0]}
        self._position = "network"
        self._ratios = [deque(maxlen=config.window) for _ in COST_STAGES]
        self._frame_ratios: deque = deque(maxlen=config.window)
        # A tracked frame's model and ratios (the path changes per frame: begin_frame swaps them in).
        radius = float(profile.stream.search_radius_px)
        tracking_model = np.array([self.model.tracking_stages_ms(tracking_rung(s, profile.stream), radius) for s in self.settings])
        self._paths = {
            False: (self._stage_model, self._ratios, self._frame_ratios),
            True: (tracking_model, [deque(maxlen=config.window) for _ in COST_STAGES], deque(maxlen=config.window)),
        }
        # A given prior (no network): the features alone in front, as the overlap twins, with its own
        # front ratios (the frames with the network measure the network there, the tracked frames their
        # rung against another model) and tail; its place search is what a frame with the network runs:
        # it learns from (and into) those ratios.
        given_model = np.array([self.model.stages_ms(dataclasses.replace(s, prior_overlap=True)) for s in self.settings])
        given_ratios = [deque(maxlen=config.window), *self._ratios[1:]]
        self._paths["given"] = (given_model, given_ratios, deque(maxlen=config.window))
        #: the calibrated tracking rungs (empty: tracked frames run the profile's stream rung)
        self.ladder = RungLadder(self.device.tracking_rungs, self.device, profile)
        self._observed_model: np.ndarray | None = None  # the tracked frame's rung stages (the rung path)
        self.tracking = False
        self._frames_at_setting = 0
        self._frame_start = 0.0
        self.changes = 0
        self._observed = 0  # counts observe()'s changes to the ratios: the key of the cached medians
        self._cache: dict = {}

    def _start_index(self, profile: Profile) -> int:
        """The candidate nearest the profile's own (N, ε) at full resolution."""
        n, e = profile.retrieval.num_prior_frames, profile.matching.epsilon

        def distance(s):
            return (
                abs(np.log(s.num_prior_frames / n))
                + abs(np.log1p(s.epsilon) - np.log1p(e))
                + abs(np.log(s.resize_max / profile.features.resize_max))
                - 1e-3 * s.recall
            )

        return int(min(range(len(self.settings)), key=lambda i: distance(self.settings[i])))

    # --- predictions ---------------------------------------------------------------------
    @property
    def setting(self) -> GovernorSetting:
        return self.settings[self.index]

    def stage_ratios(self) -> np.ndarray:
        return self._medians(self._ratios)

    def tail_factor(self) -> float:
        return self._tail(self._frame_ratios)

    def _medians(self, ratios) -> np.ndarray:
        """Each stage's median measured/predicted ratio in ``ratios`` (1 with none), computed once per
        observed frame: the governor asks for them several times a frame, and each median of a deque
        cost ~15 us (0.3 ms of a 7 ms kitti07 tracked frame, issue 31). Read-only: shared between calls."""
        cached = self._cache.get(id(ratios))
        if cached is None or cached[0] != self._observed:
            values = np.array([statistics.median(r) if r else 1.0 for r in ratios])  # np.median's value, 15-40x sooner
            values.setflags(write=False)
            cached = self._cache[id(ratios)] = (self._observed, values)
        return cached[1]

    def _tail(self, frame_ratios) -> float:
        """:func:`tail_of` ``frame_ratios``, once per observed frame (as :meth:`_medians`)."""
        key = ("tail", id(frame_ratios))
        cached = self._cache.get(key)
        if cached is None or cached[0] != self._observed:
            cached = self._cache[key] = (self._observed, tail_of(frame_ratios, self.config.tail_quantile))
        return cached[1]

    @property
    def tracking_rung(self):
        """The rung of the tracked frame in progress (:class:`~hierloc.config.TrackingRung`), or None:
        not a tracked frame, or no calibrated rungs (the profile's stream rung)."""
        return self.ladder.rung if self.tracking and len(self.ladder) else None

    def predicted_rung_ms(self) -> np.ndarray:
        """Predicted tracked-frame time (tail) of every calibrated rung, in ``ladder.rungs`` order."""
        ratios, frame_ratios = self._paths[True][1:]
        return (self.ladder.stages * self._medians(ratios)).sum(axis=1) * self._tail(frame_ratios)

    def predicted_ms(self) -> np.ndarray:
        """Predicted frame time (tail) of every candidate, in ``self.settings`` order."""
        return (self._stage_model * self.stage_ratios()).sum(axis=1) * self.tail_factor()

    # --- before a frame --------------------------------------------------------------------
    def network_fits(self) -> bool:
        """Whether a setting that waits for the frame's own network (no overlap twin) is predicted
        (tail) under ``target_fraction * budget``; True without a network."""
        if not self.model.with_network:
            return True
        model, ratios, frame_ratios = self._paths[False]
        predicted = (model * self._medians(ratios)).sum(axis=1) * self._tail(frame_ratios)
        return bool((predicted[~self._overlap] <= self.config.target_fraction * self.budget_ms).any())

    def _use_position(self, name: str) -> None:
        """Keep the current path's ladder position and take ``name``'s."""
        self._positions[self._position] = [self.index, self._frames_at_setting]
        self._position = name
        self.index, self._frames_at_setting = self._positions[name]

    def begin_frame(self, tracking: bool = False, given_prior: bool = False, started: float | None = None) -> GovernorSetting:
        """Choose the frame's setting (and start the in-frame clock, or take ``started``, a value of
        ``clock`` when the caller's frame began); ``tracking``: a stream's
        tracked frame, predicted and measured with the tracking path's model; ``given_prior`` (not
        tracking): the frame's prior frames need no network, its own model and ladder position."""
        self.tracking = bool(tracking)
        given = bool(given_prior) and not self.tracking
        self._use_position("given" if given else "network")
        self._stage_model, self._ratios, self._frame_ratios = self._paths["given" if given else self.tracking]
        self._observed_model = None
        if self.tracking and len(self.ladder):
            self._decide_rung()  # the setting is held: the tracked frame's cost is its rung's
        else:
            self._decide()
        self._frame_start = self.clock() if started is None else float(started)
        return self.setting

    def _given_predicted_ms(self) -> np.ndarray:
        model, ratios, frame_ratios = self._paths["given"]
        predicted = (model * self._medians(ratios)).sum(axis=1) * self._tail(frame_ratios)
        if not self.allow_overlap:
            predicted[self._overlap] = np.inf
        return predicted

    def given_prior_setting(self) -> GovernorSetting:
        """Within a frame (a failed tracked frame that relocalizes with prior frames that need no
        network): the most accurate setting whose given-prior prediction (features again, the place
        search) fits the time left, else the cheapest. Neither the frame's clock nor a ladder position moves."""
        predicted = self._given_predicted_ms()
        fit = np.flatnonzero(predicted <= self.remaining_ms())
        return self.settings[int(fit[0]) if len(fit) else int(np.argmin(predicted))]

    def _decide(self) -> None:
        predicted = self.predicted_ms()
        if not self.allow_overlap:  # the twins, and the calibrated settings with the prior overlap too
            predicted[self._overlap] = np.inf
        new, decision = step(predicted, self.index, self._frames_at_setting, self.config, self.budget_ms)
        if decision:
            self.index = new
            self._frames_at_setting = 0
            self.changes += 1

    def _decide_rung(self) -> None:
        ladder = self.ladder
        new, decision = step(self.predicted_rung_ms(), ladder.index, ladder.frames_at, self.config, self.budget_ms)
        if decision:
            ladder.index = new
            ladder.frames_at = 0
            ladder.changes += 1
        self._observed_model = ladder.stages[ladder.index]

    # --- within a frame --------------------------------------------------------------------
    def elapsed_ms(self) -> float:
        return (self.clock() - self._frame_start) * 1e3

    def deadline(self) -> float:
        """The frame's deadline as a value of ``clock`` (the localizer's and PnP's hook)."""
        return self._frame_start + self.config.target_fraction * self.budget_ms / 1e3

    def remaining_ms(self) -> float:
        return self.config.target_fraction * self.budget_ms - self.elapsed_ms()

    def place_fits(self, keypoints: int, place_points: int, epsilon: float, places_tried: int) -> bool:
        """Whether one more place (matching plus the shortest useful RANSAC) fits in the time left.
        The first place is always tried: skipping it is a certain failure."""
        if not self.config.deadline or places_tried == 0:
            return True
        ratios = self.stage_ratios()
        matches = self.setting.matches or keypoints * 0.1
        cost = (
            self.model.matching_place_ms(epsilon, keypoints, place_points) * ratios[2]
            + self.model.pnp_place_ms(matches, MIN_POSE_ITERATIONS) * ratios[3]
        )
        return cost <= self.remaining_ms()

    def relocalization_fits(self, keypoints: int, place_points: int, epsilon: float, reextract: bool = False, network: bool = True) -> bool:
        """Whether the network and one more place search (matching plus the shortest useful RANSAC)
        fit in the time left: a tracked frame whose places failed relocalizes only then. ``reextract``:
        the tracked pass ran at the stream's tracking rung, so the relocalization extracts the
        setting's features again (their cost counts too). ``network`` False: prior frames that need
        no network (the stream's background prior), so only the features and the search count."""
        if not self.config.deadline:
            return True
        ratios = self.stage_ratios()
        s = self.setting
        matches = s.matches or keypoints * 0.1
        features = self.model.features_ms(s.working_mpixels, s.keypoints) if reextract else 0.0
        keypoints = max(keypoints, s.keypoints) if reextract else keypoints  # the full setting's keypoints match next
        cost = (
            ((self.model.prior_ms() if network else 0.0) + features) * ratios[0]
            + self.model.matching_place_ms(epsilon, keypoints, place_points) * ratios[2]
            + self.model.pnp_place_ms(matches, MIN_POSE_ITERATIONS) * ratios[3]
        )
        return cost <= self.remaining_ms()

    def pose_iterations(self, matches: int, cap: int) -> int:
        """The RANSAC iteration cap that the time left allows (at least ``MIN_POSE_ITERATIONS``)."""
        if not self.config.deadline:
            return int(cap)
        ratio = self.stage_ratios()[3]
        per_iteration = self.device.pnp_per_mmatch_iteration_ms * matches / 1e6 * ratio
        if per_iteration <= 0:
            return int(cap)
        allowed = (self.remaining_ms() - self.device.pnp_base_ms * ratio) / per_iteration
        return int(np.clip(allowed, MIN_POSE_ITERATIONS, cap))

    # --- after a frame ---------------------------------------------------------------------
    def observe(self, timings: dict[str, float], relocalized: bool = False) -> None:
        """Take the frame's measured stage times (ms, the profiler's names) into account.
        ``relocalized``: a tracked frame that ran the hierarchy too (the network, another place
        search): with calibrated rungs its time is not the rung's (``relocalization_fits`` bounds
        it), so it teaches the rung ratios nothing."""
        rung_path = self._observed_model is not None
        if rung_path and relocalized:
            self.ladder.frames_at += 1
            return
        total = float(timings.get("total", 0.0))
        back = [float(timings.get(k, 0.0)) for k in ("clustering", "matching", "pnp")]
        measured = np.array([max(total - sum(back), 0.0), *back])
        model = self._observed_model if rung_path else self._stage_model[self.index]
        for ratios, m, p in zip(self._ratios, measured, model):
            if p > 0.05:  # a stage the model gives ~0 ms carries no ratio
                ratios.append(m / p)
        self._observed += 1  # every cached median and tail is stale now
        predicted = float((model * self.stage_ratios()).sum())
        if predicted > 0:
            self._frame_ratios.append(total / predicted)
            self._observed += 1
        if rung_path:
            self.ladder.frames_at += 1
        else:
            self._frames_at_setting += 1


def budget_profile(profile: Profile, budget_ms: float | None, device: str | None = None) -> Profile:
    """``--budget MS [--device D]`` of replay and serve: the governor on at that budget with that
    device cost model (``None``: as the profile has it). The device file is read here, so a bad
    one is refused before any work."""
    if device:
        config_load_device(device)
        profile = profile.replace(governor={"device": str(device)})
    if budget_ms is None:
        return profile
    if not math.isfinite(budget_ms) or not budget_ms > 0:
        raise ValueError(f"--budget must be > 0 ms, got {budget_ms}")
    profile = profile.replace(governor={"enabled": True, "frame_budget_ms": float(budget_ms)})
    device_model(profile)  # refused now, not at the first frame
    return profile


# --- the frame's budget, as the localizer sees it ----------------------------------------------
class NoBudget:
    """A frame's :class:`~hierloc.config.Knobs` and optional deadline (a ``clock()`` value),
    with no governor: the profile's knobs, or the caller's. The localizer asks it before each
    place after the first (:meth:`stop_before`) and for the RANSAC cap (:meth:`pose_iterations`),
    and hands it the frame's timings (:meth:`observe`)."""

    #: the tracked frame's calibrated tracking rung (:class:`~hierloc.config.TrackingRung`): its
    #: keypoints, working size and guided window; None: the profile's stream rung
    rung = None

    def __init__(self, knobs, deadline: float | None = None, clock=time.perf_counter):
        self.knobs = knobs
        self.deadline = deadline
        self.clock = clock
        self.relocalizing = False  # a tracked frame that runs the hierarchy too (Localizer.reprior)

    def stop_before(self, index: int, points: int, tried: int, keypoints: int) -> str:
        """Why place ``index`` (of ``points`` points) must not be started ("" when it may)."""
        if self.deadline is not None and tried and self.clock() >= self.deadline:
            return f"deadline passed after {tried} place(s)"
        return ""

    def pose_iterations(self, matches: int, cap: int) -> int:
        return int(cap)

    def direct_fits(self, points: int, keypoints: int) -> bool:
        """Whether matching the whole map (``points``) may start: without a cost model, while the
        deadline has not passed."""
        return self.deadline is None or self.clock() < self.deadline

    def second_pass_fits(self, predicted_ms: float) -> bool:
        """Whether a tracked frame's second guided pass, predicted to take ``predicted_ms``, ends
        before the deadline (none: it fits)."""
        return self.deadline is None or self.clock() + float(predicted_ms) / 1e3 <= self.deadline

    def search_fits(self, points: int, keypoints: int) -> bool:
        """Whether a place search of ``points`` may start after a tracked frame's guided pass: without a
        cost model, while the deadline has not passed."""
        return self.deadline is None or self.clock() < self.deadline

    def relocalization_fits(self, points: int, keypoints: int, reextract: bool = False, network: bool = True) -> bool:
        """Whether a failed tracked frame may run the hierarchy too (the network unless ``network``
        is False, a place search of about ``points``, with ``reextract`` the full features again):
        without a cost model, while the deadline has not passed."""
        return self.deadline is None or self.clock() < self.deadline

    def use_given_prior(self) -> None:
        """A relocalization with prior frames that need no network: the same knobs (no governor)."""

    def observe(self, timings: dict[str, float]) -> None:
        """Nothing learns from the frame."""


class GovernedBudget(NoBudget):
    """The governor's rung for this frame, its deadline (unless the caller gives one), and its
    in-frame hooks: a place predicted not to fit is not started, RANSAC is capped by the time left."""

    def __init__(self, governor: Governor, deadline: float | None = None, tracking: bool = False, given_prior: bool = False, started=None):
        knobs = governor.begin_frame(tracking, given_prior, started).to_knobs()
        if deadline is None and governor.config.deadline:
            deadline = governor.deadline()
        super().__init__(knobs, deadline, governor.clock)
        self.governor = governor
        self.rung = governor.tracking_rung

    def stop_before(self, index: int, points: int, tried: int, keypoints: int) -> str:
        why = super().stop_before(index, points, tried, keypoints)
        if not why and not self.governor.place_fits(keypoints, points, self.knobs.epsilon, tried):
            why = f"deadline: place {index} cannot fit in the budget"
        return why

    def pose_iterations(self, matches: int, cap: int) -> int:
        return self.governor.pose_iterations(matches, cap)

    def direct_fits(self, points: int, keypoints: int) -> bool:
        """The cost model's say: matching every point plus the shortest useful RANSAC fits the time left."""
        return super().direct_fits(points, keypoints) and self.governor.place_fits(keypoints, points, self.knobs.epsilon, 1)

    def search_fits(self, points: int, keypoints: int) -> bool:
        """The cost model's say: matching ``points`` plus the shortest useful RANSAC fits the time left."""
        return super().search_fits(points, keypoints) and self.governor.place_fits(keypoints, points, self.knobs.epsilon, 1)

    def relocalization_fits(self, points: int, keypoints: int, reextract: bool = False, network: bool = True) -> bool:
        """The cost model's say: the network (unless ``network`` is False) and one more place search
        (and the features again) fit the time left."""
        return super().relocalization_fits(points, keypoints) and self.governor.relocalization_fits(
            keypoints, points, self.knobs.epsilon, reextract, network
        )

    def use_given_prior(self) -> None:
        """A failed tracked frame relocalizes with prior frames that need no network: the knobs the
        time left affords that (:meth:`Governor.given_prior_setting`), not the held setting."""
        self.knobs = self.governor.given_prior_setting().to_knobs()

    def observe(self, timings: dict[str, float]) -> None:
        self.governor.observe(timings, relocalized=self.relocalizing)
