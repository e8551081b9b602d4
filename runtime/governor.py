"""A frame-budget governor: adapts N (prior frames) and ε (matching approximation) to a budget.

The paper's trade-off table (Jetson TX2, Table 5) gives the frame time along each knob, the other
at the default (N=10, ε=3):

=====  ======  ======  ======
N         5      10      20
ms      278     451     521
ε         9       3     0.5
ms      206     451     910
=====  ======  ======  ======

Taking the two effects as independent factors, ``cost(N, ε) = 451 * fN(N) * fε(ε)`` ranks the
nine settings from cheapest to richest; that ranking is the governor's ladder (:data:`LADDER`).
The governor starts at the profile's setting (or the nearest rung), then after every frame:

* **degrades** one rung (to the next cheaper setting) when the median total time of the frames
  since the last change is over ``frame_budget_ms``;
* **recovers** one rung when that median, scaled by the paper's predicted cost ratio of the next
  richer setting, stays under ``recover_fraction * frame_budget_ms`` (hysteresis: it only climbs
  back when the richer setting is predicted to fit with margin);
* decides only once ``min_frames`` frames have been seen at the current rung, so one slow frame
  (a page fault, a first-frame warm-up) cannot move it.
"""

from __future__ import annotations

import numpy as np

TABLE_N = {5: 278.0, 10: 451.0, 20: 521.0}
TABLE_EPSILON = {9.0: 206.0, 3.0: 451.0, 0.5: 910.0}
REFERENCE_MS = 451.0


def predicted_ms(num_prior_frames: int, epsilon: float) -> float:
    return REFERENCE_MS * (TABLE_N[num_prior_frames] / REFERENCE_MS) * (TABLE_EPSILON[epsilon] / REFERENCE_MS)


#: (N, ε) from the cheapest to the richest predicted setting.
LADDER: tuple[tuple[int, float], ...] = tuple(sorted(((n, e) for n in TABLE_N for e in TABLE_EPSILON), key=lambda s: predicted_ms(*s)))


def nearest_rung(num_prior_frames: int, epsilon: float) -> int:
    """The rung whose setting is closest to the given one (log scale on both knobs)."""

    def distance(setting):
        n, e = setting
        return abs(np.log(n / max(num_prior_frames, 1))) + abs(np.log(e / max(epsilon, 1e-3)))

    return int(min(range(len(LADDER)), key=lambda i: distance(LADDER[i])))


class Governor:
    def __init__(self, profile):
        config = profile.governor
        self.budget_ms = float(config.frame_budget_ms)
        self.recover_fraction = float(config.recover_fraction)
        self.min_frames = int(config.min_frames)
        self.rung = nearest_rung(int(profile.retrieval.num_prior_frames), float(profile.matching.epsilon))
        self._frames_at_rung = 0
        self._window = np.zeros(max(self.min_frames, 1), dtype=np.float64)
        self.changes = 0

    @property
    def num_prior_frames(self) -> int:
        return LADDER[self.rung][0]

    @property
    def epsilon(self) -> float:
        return LADDER[self.rung][1]

    def update(self, profiler) -> None:
        """Take the frame just recorded by ``profiler`` (its ``total``) into account."""
        self.observe(profiler.current_ms("total"))

    def observe(self, total_ms: float) -> str:
        """Feed one frame's total time; returns "degrade", "recover" or "" (no change)."""
        self._window[self._frames_at_rung % len(self._window)] = total_ms
        self._frames_at_rung += 1
        if self._frames_at_rung < self.min_frames:
            return ""
        median = float(np.median(self._window))
        if median > self.budget_ms and self.rung > 0:
            self._move(-1)
            return "degrade"
        if self.rung + 1 < len(LADDER):
            richer = median * predicted_ms(*LADDER[self.rung + 1]) / predicted_ms(*LADDER[self.rung])
            if richer < self.recover_fraction * self.budget_ms:
                self._move(+1)
                return "recover"
        return ""

    def _move(self, step: int) -> None:
        self.rung += step
        self._frames_at_rung = 0
        self.changes += 1
