"""Battery-aware sorties: a mission longer than one battery, split into flights from home.

Each sortie takes off from home, climbs straight up to its first viewpoint's altitude, flies
its stretch of the tour in order, returns at its last viewpoint's altitude and lands: the path
:func:`recon_core.planning.constraints.flight_path` checks. Sorties are cut greedily along the tour
so that each one's estimated time stays within the battery's flight time less the reserve; the
next sortie starts at the first viewpoint the previous one did not photograph. A cut is made
only where both new home legs are safe (:func:`home_legs_ok`): the planner checked the tour's
own first and last legs, not the legs from home to a viewpoint in the middle of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon_core.geometry.camera import ViewSet
from recon_core.planning.constraints import (
    CLIMB_MARGIN_M,
    FlightConstraints,
    SafetyChecker,
    flown_path,
)


@dataclass(frozen=True)
class Sortie:
    """Viewpoints ``start`` to ``stop - 1`` of the tour, flown from home and back."""

    start: int
    stop: int
    flight_time_s: float
    path_length_m: float


def sortie_path(positions: np.ndarray, home: np.ndarray) -> np.ndarray:
    """Home, straight up to the first altitude, the viewpoints, back above home, down
    (constraints.flown_path)."""
    return flown_path(positions, home)


def sortie_time(positions: np.ndarray, home: np.ndarray, speed_m_s: float, photo_time_s: float
                ) -> tuple[float, float]:
    """(estimated flight time in s, path length in m) of one sortie over ``positions``."""
    length = float(np.linalg.norm(np.diff(sortie_path(positions, home), axis=0), axis=1).sum())
    return length / speed_m_s + photo_time_s * len(positions), length


def home_legs_ok(safety: SafetyChecker, positions: np.ndarray, home: np.ndarray,
                 constraints: FlightConstraints) -> tuple[np.ndarray, np.ndarray]:
    """Per viewpoint, whether a sortie may begin there (the climb above home to its altitude
    and the level leg to it keep the clearance and the geofence) and whether one may end there
    (the level leg back above home), as :func:`sortie_path` flies them; the planners' check
    (SafetyChecker.legs_ok, with its margin)."""
    positions = np.asarray(positions, float).reshape(-1, 3)
    home = np.asarray(home, float)
    above_home = np.column_stack([np.broadcast_to(home[:2], (len(positions), 2)), positions[:, 2]])
    climb_from = above_home.copy()
    climb_from[:, 2] = np.minimum(home[2] + constraints.min_distance_to_proxy + CLIMB_MARGIN_M,
                                  positions[:, 2])
    may_begin = safety.legs_ok(climb_from, above_home, constraints) \
        & safety.legs_ok(above_home, positions, constraints)
    may_end = safety.legs_ok(positions, above_home, constraints)
    return may_begin, may_end


def split_into_sorties(views: ViewSet, home: np.ndarray, speed_m_s: float, photo_time_s: float,
                       battery_s: float, reserve_fraction: float = 0.2,
                       may_begin: np.ndarray | None = None, may_end: np.ndarray | None = None
                       ) -> list[Sortie]:
    """Cut the tour (``views`` in flying order) into sorties of at most ``battery_s`` x (1 -
    ``reserve_fraction``) seconds each, each as long as fits. With ``may_begin`` and
    ``may_end`` (:func:`home_legs_ok`), a sortie begins and ends only at viewpoints where they
    are True, and is shortened to the last such cut. A viewpoint that alone needs more than
    a battery, or a stretch with no safe cut within one, is an error."""
    if not battery_s > 0 or not 0 <= reserve_fraction < 1 or not speed_m_s > 0:
        raise ValueError("battery time and speed must be positive and the reserve in [0, 1)")
    count = len(views.positions)
    may_begin = np.ones(count, bool) if may_begin is None else np.asarray(may_begin, bool)
    may_end = np.ones(count, bool) if may_end is None else np.asarray(may_end, bool)
    budget = battery_s * (1.0 - reserve_fraction)
    positions = np.asarray(views.positions, float)
    home = np.asarray(home, float)
    # Path length of positions[a:b] in O(1): cumulative tour legs plus the way out and back.
    legs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    horizontal = np.linalg.norm(positions[:, :2] - home[:2], axis=1)
    height = np.abs(positions[:, 2] - home[2])

    def time_and_length(a: int, b: int) -> tuple[float, float]:
        length = height[a] + horizontal[a] + legs[b - 1] - legs[a] + horizontal[b - 1] + height[b - 1]
        return length / speed_m_s + photo_time_s * (b - a), float(length)

    sorties: list[Sortie] = []
    start = 0
    while start < len(positions):
        alone, _ = time_and_length(start, start + 1)
        if alone > budget:
            raise ValueError(f"viewpoint {start} alone needs a {alone:.0f} s flight from home, over "
                             f"the {budget:.0f} s a battery allows with its reserve")
        if not may_begin[start]:
            raise ValueError(f"no sortie may begin at viewpoint {start}: the way there from home "
                             "is blocked")
        stop = start + 1
        while stop < len(positions) and time_and_length(start, stop + 1)[0] <= budget:
            stop += 1
        while stop > start and not (may_end[stop - 1] and (stop == count or may_begin[stop])):
            stop -= 1
        if stop == start:
            raise ValueError(f"no safe place to end the sortie from viewpoint {start} within one "
                             "battery: the ways home from its viewpoints, or on from the next, "
                             "are blocked")
        sorties.append(Sortie(start, stop, *time_and_length(start, stop)))
        start = stop
    return sorties
