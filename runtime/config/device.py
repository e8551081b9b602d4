"""A device cost model (what ``hierloc calibrate`` writes, ``profiles/devices/*.yaml``): the knobs one
frame runs with, the governor's calibrated settings (rungs), matching costs and tracking rungs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from .fields import ProfileError, _check


@dataclass(frozen=True)
class Knobs:
    """What one frame runs with: the paper's N and ε, the query's working resolution and keypoint
    budget, places tried, the RANSAC cap, stream overlap. From the profile (:meth:`of_profile`),
    the governor's rung (:meth:`GovernorSetting.to_knobs`) or the caller; ``Result.setting``."""

    num_prior_frames: int = 10  # the paper's N
    epsilon: float = 3.0  # the paper's ε
    resize_max: int = 640  # query working resolution (longer side, px): what moves SIFT's cost
    max_keypoints: int = 2000
    max_places: int = 0  # places tried at most (0: all)
    pose_iterations: int = 10_000  # RANSAC iteration cap
    # Stream overlap: the network of frame k runs beside all of frame k (SIFT, matching, PnP) and
    # frame k uses frame k-1's prior frames (the robot moved one frame since: measured in recall).
    prior_overlap: bool = False

    @classmethod
    def of_profile(cls, profile) -> Knobs:
        """The profile's own knobs (what runs without a governor)."""
        return cls(
            num_prior_frames=int(profile.retrieval.num_prior_frames),
            epsilon=float(profile.matching.epsilon),
            resize_max=int(profile.features.resize_max),
            max_keypoints=int(profile.features.max_keypoints),
            max_places=int(profile.localizer.max_places),
            pose_iterations=int(profile.pose.iterations),
        )

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in KNOB_FIELDS}


#: The knobs' one order (reports, calibration tables, ``GovernorSetting.knobs``).
KNOB_FIELDS = tuple(f.name for f in dataclasses.fields(Knobs))


@dataclass(frozen=True)
class GovernorSetting(Knobs):
    """One candidate setting of the governor (a rung): its :class:`Knobs` (inherited, so one record:
    the first seven fields, flat as the device files write them) and what calibration measured for
    it (frozen like the knobs: calibration makes a new one with ``dataclasses.replace``)."""

    # measured at calibration (hierloc calibrate), medians over the calibration frames
    recall: float = 0.0  # the governor's order: the most accurate setting that fits wins
    keypoints: float = 0.0
    working_mpixels: float = 0.0
    places_tried: float = 1.0
    place_points: float = 0.0  # 3D points of a tried place
    matches: float = 0.0  # 2D-3D matches of a tried place
    pose_iterations_run: float = 0.0  # RANSAC iterations a PnP ran (early exits, time cap); 0: the cap
    total_ms: float = 0.0  # measured total p50 (for reports; predictions come from the model)

    def validate(self) -> None:
        _check(self.num_prior_frames > 0, "num_prior_frames must be > 0")
        _check(self.epsilon >= 0, "epsilon must be >= 0")
        _check(self.resize_max >= 64, "resize_max must be >= 64")
        _check(self.max_keypoints > 0, "max_keypoints must be > 0")
        _check(self.max_places >= 0, "max_places must be >= 0")
        _check(self.pose_iterations > 0, "pose_iterations must be > 0")
        _check(0 <= self.recall <= 1, "recall must be in [0, 1]")
        _check(
            min(self.keypoints, self.working_mpixels, self.place_points, self.matches, self.total_ms, self.pose_iterations_run) >= 0,
            "measured quantities must be >= 0",
        )
        _check(self.places_tried >= 0, "places_tried must be >= 0")

    def to_knobs(self) -> Knobs:
        return Knobs(**{name: getattr(self, name) for name in KNOB_FIELDS})

    def knobs(self) -> tuple:
        return tuple(getattr(self, name) for name in KNOB_FIELDS)


@dataclass
class MatchingCost:
    """Matching one place at one ε: ``base_ms + per_mpair_ms * keypoints * place_points / 1e6``."""

    epsilon: float = 3.0
    base_ms: float = 0.0
    per_mpair_ms: float = 0.0

    def validate(self) -> None:
        _check(self.epsilon >= 0, "epsilon must be >= 0")
        _check(self.base_ms >= 0 and self.per_mpair_ms >= 0, "matching costs must be >= 0")


#: what a tracked frame runs (``TrackingRung.kind``, ``stream.tracking``)
TRACKING_KINDS = ("features", "flow")


@dataclass
class TrackingRung:
    """A stream's tracking rung as ``hierloc calibrate`` measured it (issue 31): the tracked frames'
    keypoint budget and working size (``stream.max_keypoints`` / ``stream.resize_max``, 0: the
    profile's) and guided window, their per-stage p50 costs (ms, tracked frames only) and the
    stream's recall (every frame, relocalizations included) on the calibration queries in order."""

    max_keypoints: int = 0
    resize_max: int = 0
    search_radius_px: float = 24.0
    features_ms: float = 0.0
    matching_ms: float = 0.0
    pnp_ms: float = 0.0
    total_ms: float = 0.0  # p50 over every frame of the stream (tracked and relocalized)
    recall: float = 0.0
    tracked_share: float = 0.0
    # "features": SIFT at this size, guided matching, PnP; "flow" (hierloc.stream.flow): the last inliers
    # tracked by optical flow, PnP, with a SIFT pass at this rung's size and window when the flow fails or
    # every stream.flow_max_frames frames (its stages: all its tracked frames' p50s, as any rung's)
    kind: Literal["features", "flow"] = "features"

    def validate(self) -> None:
        _check(self.kind in TRACKING_KINDS, f"kind must be one of {', '.join(TRACKING_KINDS)}, got {self.kind!r}")
        _check(min(self.max_keypoints, self.resize_max) >= 0, "max_keypoints and resize_max must be >= 0 (0: the profile's)")
        _check(self.search_radius_px > 0, "search_radius_px must be > 0")
        _check(min(self.features_ms, self.matching_ms, self.pnp_ms, self.total_ms) >= 0, "stage costs must be >= 0")
        _check(0 <= self.recall <= 1 and 0 <= self.tracked_share <= 1, "recall and tracked_share must be in [0, 1]")


@dataclass
class DeviceConfig:
    """A cost model of this device, per stage (ms), fitted by ``hierloc calibrate``.

    * front (network beside the local features when ``concurrent``, else after them):
      ``features = features_base_ms + features_per_mpixel_ms * working_mpixels + features_per_kkeypoint_ms * keypoints / 1e3``,
      ``network_ms + global_search_ms``;
    * ``clustering_ms`` per frame;
    * per place tried: matching (:class:`MatchingCost` of the nearest ε) and
      ``pnp = pnp_base_ms + pnp_per_mmatch_iteration_ms * matches * iterations / 1e6``.
    """

    name: str = ""
    source: str = ""  # how and where it was measured (or the reference it was copied from)
    reference_only: bool = False  # a published table, not measured on this device
    concurrent: bool = True
    network_ms: float = 0.0
    global_search_ms: float = 0.0
    features_base_ms: float = 0.0
    features_per_mpixel_ms: float = 0.0
    features_per_kkeypoint_ms: float = 0.0
    clustering_ms: float = 0.0
    matching: list[MatchingCost] = field(default_factory=list)
    pnp_base_ms: float = 0.0
    pnp_per_mmatch_iteration_ms: float = 0.0
    settings: list[GovernorSetting] = field(default_factory=list)
    # the stream's tracking rungs measured here (optional: device files written before them load)
    tracking_rungs: list[TrackingRung] = field(default_factory=list)

    def validate(self) -> None:
        costs = (
            self.network_ms,
            self.global_search_ms,
            self.features_base_ms,
            self.features_per_mpixel_ms,
            self.features_per_kkeypoint_ms,
            self.clustering_ms,
            self.pnp_base_ms,
            self.pnp_per_mmatch_iteration_ms,
        )
        _check(min(costs) >= 0, "stage costs must be >= 0")
        for i, cost in enumerate(self.matching):
            try:
                cost.validate()
            except ProfileError as error:
                raise ProfileError(f"matching[{i}].{error}") from None
        for i, setting in enumerate(self.settings):
            try:
                setting.validate()
            except ProfileError as error:
                raise ProfileError(f"settings[{i}].{error}") from None
        knobs = [s.knobs() for s in self.settings]
        _check(len(set(knobs)) == len(knobs), "settings: two settings have the same knobs")
        for i, rung in enumerate(self.tracking_rungs):
            try:
                rung.validate()
            except ProfileError as error:
                raise ProfileError(f"tracking_rungs[{i}].{error}") from None
