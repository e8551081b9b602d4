"""The governor's cost side (issue 16, issue 31 item 5): the device cost model a frame budget plans
with (:func:`device_model`: the profile's in memory, else the device file ``governor.device`` names;
a reference table is refused), its per-stage predictions of a setting (:class:`CostModel`), and a
tracking rung as a stream's tracked frame runs it (:func:`tracking_rung`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import DeviceConfig, GovernorSetting, Profile, ProfileError
from ..config import load_device as config_load_device


def device_model(profile: Profile) -> DeviceConfig:
    """The device cost model the governor plans with: the profile's in memory (tests,
    benchmarks), else the device file ``governor.device`` names. None is refused: a governor
    planning with another machine's costs would miss every budget without saying why."""
    if profile.device is not None:
        return profile.device
    if not profile.governor.device:
        raise ProfileError(
            f"profile {profile.name!r}: a frame budget needs this device's cost model (governor.device): measure it with "
            "`hierloc calibrate --map M --images DIR --queries LIST --out devices/BOARD.yaml` and pass --device "
            "devices/BOARD.yaml (on a 2-core x86 like the one it was measured on: --device x86-2core)"
        )
    device = config_load_device(profile.governor.device)
    if device.reference_only:  # e.g. the paper's TX2 table: its board cannot run hierloc
        raise ProfileError(
            f"device {device.name!r} ({profile.governor.device}) is a published reference table, not measured on a device "
            "hierloc runs on: calibrate this one (`hierloc calibrate ... --out devices/BOARD.yaml`) and pass --device"
        )
    return device


class CostModel:
    """Per-stage predictions of the device model (milliseconds, before online correction)."""

    def __init__(self, device: DeviceConfig, with_network: bool = True, concurrent: bool = True):
        self.device = device
        self.with_network = with_network
        self.concurrent = concurrent and device.concurrent
        self._matching = sorted(device.matching, key=lambda c: c.epsilon)

    def features_ms(self, working_mpixels: float, keypoints: float) -> float:
        d = self.device
        return d.features_base_ms + d.features_per_mpixel_ms * working_mpixels + d.features_per_kkeypoint_ms * keypoints / 1e3

    def prior_ms(self) -> float:
        return self.device.network_ms + self.device.global_search_ms if self.with_network else 0.0

    def front_ms(self, working_mpixels: float, keypoints: float) -> float:
        features, prior = self.features_ms(working_mpixels, keypoints), self.prior_ms()
        return max(features, prior) if self.concurrent else features + prior

    def matching_place_ms(self, epsilon: float, keypoints: float, place_points: float) -> float:
        if not self._matching:
            return 0.0
        cost = min(self._matching, key=lambda c: abs(np.log1p(c.epsilon) - np.log1p(epsilon)))
        return cost.base_ms + cost.per_mpair_ms * keypoints * place_points / 1e6

    def pnp_place_ms(self, matches: float, iterations: float) -> float:
        d = self.device
        return d.pnp_base_ms + d.pnp_per_mmatch_iteration_ms * matches * iterations / 1e6

    def tracking_stages_ms(self, s: GovernorSetting, search_radius_px: float) -> np.ndarray:
        """``COST_STAGES`` of a tracked frame: the features alone, guided matching over the points
        in each keypoint's window (one pooled place), PnP."""
        share = min(1.0, np.pi * search_radius_px**2 / max(s.working_mpixels * 1e6, 1.0))
        points = s.places_tried * s.place_points * share
        return np.array(
            [
                self.features_ms(s.working_mpixels, s.keypoints),
                self.device.clustering_ms,
                self.matching_place_ms(s.epsilon, s.keypoints, points),
                self.pnp_place_ms(s.matches, s.pose_iterations_run or s.pose_iterations),
            ]
        )

    def stages_ms(self, s: GovernorSetting) -> np.ndarray:
        """Predicted ms of ``COST_STAGES`` for one setting, from its calibrated frame quantities."""
        front = self.features_ms(s.working_mpixels, s.keypoints) if s.prior_overlap else self.front_ms(s.working_mpixels, s.keypoints)
        return np.array(
            [
                front,
                self.device.clustering_ms,
                s.places_tried * self.matching_place_ms(s.epsilon, s.keypoints, s.place_points),
                s.places_tried * self.pnp_place_ms(s.matches, s.pose_iterations_run or s.pose_iterations),
            ]
        )


def tracking_rung(s: GovernorSetting, stream) -> GovernorSetting:
    """A rung as a stream's tracked frame runs it: its keypoints and working size capped by
    ``stream.max_keypoints`` / ``stream.resize_max`` (0: the rung's own), the frame quantities scaled."""
    keypoints = min(s.max_keypoints, stream.max_keypoints or s.max_keypoints)
    size = min(s.resize_max, stream.resize_max or s.resize_max)
    if (keypoints, size) == (s.max_keypoints, s.resize_max):
        return s
    scale = size / max(s.resize_max, 1)
    return dataclasses.replace(
        s,
        max_keypoints=keypoints,
        resize_max=size,
        keypoints=min(s.keypoints, keypoints),
        working_mpixels=s.working_mpixels * scale**2,
    )
