"""The optimisation steps the planners share, on an :class:`IncrementalEvaluator`:

* :func:`eliminate_redundant`: Zhou et al. 2020's min-max view elimination;
* :func:`adjust_views`: Smith et al. 2018's per-view downhill-simplex (Nelder-Mead) search;
* pose helpers (compass heading and gimbal pitch, the pose's degrees of freedom for a gimbal
  camera on a multicopter).
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from recon_core.geometry.frames import gimbal_to_optical, optical_to_gimbal
from recon_core.planning.constraints import FlightConstraints, SafetyChecker
from recon_core.planning.evaluation import Edit, IncrementalEvaluator, Pose

PREDICTOR_TARGETS = {"smith": 3.0, "visible_count": 5.0}
"""Default reconstructability a planner aims every point at, per predictor; predictors not
listed score in [0, 1] like the paper's learned one and get ``UNIT_TARGET``."""
UNIT_TARGET = 0.8


def target_for(predictor: str, target: float) -> float:
    """A planner's ``target`` parameter, with 0 meaning the predictor's default."""
    return target if target > 0 else PREDICTOR_TARGETS.get(predictor, UNIT_TARGET)


def pose_from(position, heading_deg: float, pitch_deg: float) -> Pose:
    return Pose(np.asarray(position, dtype=float), gimbal_to_optical(heading_deg, pitch_deg))


def capped_gain(edit: Edit, evaluator: IncrementalEvaluator, cap: float) -> float:
    """Rise of the summed reconstructability of the affected points, each counted up to
    ``cap``: above it a point is well enough covered, so views go where they are needed."""
    before = np.minimum(evaluator.values[edit.points], cap).sum()
    return float(np.minimum(edit.values, cap).sum() - before)


@dataclass
class Budget:
    """When an optimisation step must stop: a wall-clock deadline or a work limit, whichever
    comes first."""

    deadline: float = float("inf")
    """time.monotonic() after which no new work starts."""
    evaluator: IncrementalEvaluator | None = None
    """The evaluator whose ``points_predicted`` the work limit counts."""
    points_limit: int = 0
    """``evaluator.points_predicted`` at which no new work starts; 0 = no work limit."""

    def __post_init__(self):
        if self.points_limit and self.evaluator is None:
            raise ValueError("a work limit (points_limit) needs the evaluator it counts")

    @classmethod
    def starting_now(cls, time_limit_s: float, evaluator: IncrementalEvaluator,
                     work_limit_points: int, started: float | None = None,
                     reserve_s: float = 0.0) -> Budget:
        """``time_limit_s`` from ``started`` (time.monotonic(); default now), less
        ``reserve_s`` kept for what follows the search, and ``work_limit_points`` more scored
        points from now (0 = no limit)."""
        started = time.monotonic() if started is None else started
        deadline = started + time_limit_s - reserve_s if time_limit_s else float("inf")
        limit = evaluator.points_predicted + work_limit_points if work_limit_points else 0
        return cls(deadline, evaluator, limit)

    def expired(self) -> bool:
        if self.points_limit and self.evaluator.points_predicted >= self.points_limit:
            return True
        return time.monotonic() > self.deadline


PROBE_POINTS = 64
"""Points under the threshold that :func:`redundancy` predicts first (see there)."""
BOUND = -1
"""Heap stamp of an upper bound of a redundancy: older than every edit, so always stale."""


def redundancy(evaluator: IncrementalEvaluator, slot: int, threshold: float, probe: int = 0) -> float:
    """Zhou-style redundancy of one view: the worst value any point it sees keeps without it,
    where a point already under ``threshold`` counts as threshold minus what it would lose.
    A view may go when its redundancy is at least the threshold: no point it sees drops below
    the threshold and no point already below loses anything. Infinite for a view that sees
    nothing.

    ``probe`` > 0 first predicts only that many of the view's points under the threshold,
    those the fewest views see (they lose the most): if one of them loses, the view must stay,
    and that point's value is returned, an upper bound of the redundancy that is already under
    the threshold. Early in a plan most points are under it and nearly every view stays, so
    this costs a fraction of the full test, and the views the rule removes, and their order,
    are the same."""
    return redundancy_or_bound(evaluator, slot, threshold, probe)[0]


def redundancy_or_bound(evaluator: IncrementalEvaluator, slot: int, threshold: float,
                        probe: int) -> tuple[float, bool]:
    """(:func:`redundancy`, True), or (the probe's upper bound of it, False) where the probe
    found a point that loses."""
    seen = evaluator.seen_by(slot)
    if len(seen) == 0:
        return float("inf"), True
    if probe:
        weak = seen[evaluator.values[seen] < threshold]
        if len(weak) > probe:
            fewest = weak[np.argsort(evaluator.views_per_point()[weak], kind="stable")[:probe]]
            fewest.sort()
            bound = float((threshold + evaluator.values_after(fewest, remove=(slot,))
                           - evaluator.values[fewest]).min())
            if bound < threshold:
                return bound, False
    edit = evaluator.try_edit(remove=(slot,))
    before = evaluator.values[edit.points]
    kept = np.where(before >= threshold, edit.values, threshold + edit.values - before)
    return float(kept.min()), True


def eliminate_redundant(evaluator: IncrementalEvaluator, threshold: float, max_views: int,
                        check_canceled, budget: Budget | None = None,
                        slots: list[int] | None = None, remove_redundant: bool = True,
                        on_removed=None) -> int:
    """Remove the most redundant view while its redundancy is at least ``threshold`` (the
    min-max rule), and, while more than ``max_views`` (0 = no limit) remain, the least harmful
    ones regardless. ``slots`` limits the candidates (default: every view); with
    ``remove_redundant`` False only the budget is enforced; ``on_removed()`` is called after
    each removal (progress feedback). Returns how many were removed.

    A lazy max-heap keeps the redundancies, each recomputed when it reaches the top after a
    removal changed its points. Where removing a view can only lower the others' values (the
    predictor's ``views_only_raise``: Smith's, the view count), a stale entry is an upper
    bound, so the rule ends when the top falls under the threshold. A learned predictor can
    rise when a view goes, so there every stale entry is recomputed first, and the rule goes
    on if one reaches the threshold: the views removed do not depend on the order in which
    redundancies were computed, nor on probing. Once the budget is spent, the views still
    over ``max_views`` go in one step, most redundant first by the values known then (views
    whose redundancy was not computed in time go last, in the order of ``slots``), so a dense
    start meets the image budget without overrunning the time.
    """
    budget = budget or Budget()
    candidates = evaluator.slots if slots is None else list(slots)
    # Under the budget only the threshold rule removes views, and it needs exact values only
    # of the views at or over the threshold: the others may be probed (see redundancy).
    # Over it, the views go most redundant first whatever the threshold, so every value that
    # reaches the top must be exact; the heap starts from the probes' upper bounds all the
    # same, marked stale (stamp BOUND) so that each is made exact when it reaches the top
    # (lazy greedy: an exact value at the top is at least every bound under it).
    over_at_start = bool(max_views) and len(evaluator) > max_views
    probe = 0 if over_at_start else PROBE_POINTS
    changed_at = np.zeros(len(evaluator.points), dtype=np.int64)
    edits = 1
    heap = []
    for slot in candidates:
        check_canceled()
        if budget.expired():
            heap.append((np.inf, slot, edits))
            continue
        value, exact = redundancy_or_bound(evaluator, slot, threshold, PROBE_POINTS)
        heap.append((-value, slot, BOUND if over_at_start and not exact else edits))
    heapq.heapify(heap)
    removed = 0
    views_only_raise = getattr(evaluator.predictor, "views_only_raise", False)

    def stale(slot: int, stamp: int) -> bool:
        seen = evaluator.seen_by(slot)
        return bool(len(seen)) and changed_at[seen].max() > stamp

    def refresh_stale() -> bool:
        """Recompute every stale entry (until the budget ends); True when one reaches the
        threshold."""
        risen = False
        for index, (_, slot, stamp) in enumerate(heap):
            check_canceled()
            if budget.expired():
                break
            if stale(slot, stamp):
                value = redundancy(evaluator, slot, threshold, probe)
                heap[index] = (-value, slot, edits)
                risen |= value >= threshold
        heapq.heapify(heap)
        return risen

    while heap:
        check_canceled()
        over_budget = bool(max_views) and len(evaluator) > max_views
        if over_budget and budget.expired():
            rank = {slot: index for index, slot in enumerate(candidates)}
            excess = [slot for _, slot, _ in sorted(heap, key=lambda entry: (entry[0], rank[entry[1]]))]
            excess = excess[:len(evaluator) - max_views]
            evaluator.remove(excess)
            return removed + len(excess)
        if not over_budget and budget.expired():
            break
        negative, slot, stamp = heap[0]
        if not over_budget and (not remove_redundant or -negative < threshold):
            if remove_redundant and not views_only_raise and refresh_stale():
                continue
            break
        heapq.heappop(heap)
        seen = evaluator.seen_by(slot)
        if stale(slot, stamp):
            heapq.heappush(heap, (-redundancy(evaluator, slot, threshold, probe), slot, edits))
            continue
        edits += 1
        changed_at[seen] = edits
        evaluator.remove([slot])
        removed += 1
        if on_removed is not None:
            on_removed()
    return removed


@dataclass
class AdjustSettings:
    """How one view is searched (see :func:`adjust_views`)."""

    step_m: float
    step_deg: float
    max_evaluations: int
    cap: float
    min_gain: float
    sample_points: int = 0
    """Score each candidate pose on about this many of the points it affects (a fixed random
    sample per view), then check the best pose on all of them before applying it; 0 = every
    point, every time."""
    scored: np.ndarray | None = None
    """Boolean mask over the evaluator's points: score candidate poses on the affected points
    in it instead (the iterative planner's drawn points), checking the best on all."""


def adjust_view(evaluator: IncrementalEvaluator, slot: int, settings: AdjustSettings,
                safety: SafetyChecker, constraints: FlightConstraints, check_canceled
                ) -> int | None:
    """Nelder-Mead over (x, y, z, heading, pitch) of one view from its current pose; the
    objective is the capped gain of the affected points (or of some of them, see
    ``AdjustSettings.scored`` and ``sample_points``), unsafe poses scoring nothing. Applies the best pose
    when its gain over every affected point is more than ``min_gain``; returns the view's new
    slot, or None when it stays."""
    start = evaluator.pose(slot)
    heading0, pitch0 = (float(v) for v in optical_to_gimbal(start.rotation))
    seen_now = evaluator.seen_by(slot)
    sampled = settings.scored
    if sampled is None and settings.sample_points and len(seen_now) > settings.sample_points:
        rng = np.random.default_rng(slot)
        sampled = rng.random(len(evaluator.points)) < settings.sample_points / len(seen_now)
    best: dict = {"gain": settings.min_gain, "pose": None, "seen": None, "edit": None}

    def gain_of(pose: Pose) -> tuple[float, np.ndarray, Edit | None]:
        """The pose's gain, what it sees, and the edit when every point was predicted."""
        seen = evaluator.visible_points(pose)
        if sampled is None:
            edit = evaluator.try_edit(remove=(slot,), add=(pose,), add_seen=(seen,))
            return capped_gain(edit, evaluator, settings.cap), seen, edit
        affected = np.union1d(seen_now, seen)
        points = affected[sampled[affected]]
        if len(points) == 0:
            return 0.0, seen, None
        after = evaluator.values_after(points, remove=(slot,), add=(pose,), add_seen=(seen,))
        before = evaluator.values[points]
        return float(np.minimum(after, settings.cap).sum()
                     - np.minimum(before, settings.cap).sum()), seen, None

    def loss(x: np.ndarray) -> float:
        check_canceled()
        position = start.position + x[:3]
        pitch = pitch0 + x[4]
        if not -90.0 <= pitch <= 0.0 or not safety.viewpoints_ok(position, constraints)[0]:
            return 1.0  # worse than staying (gain 0)
        pose = pose_from(position, heading0 + x[3], pitch)
        gain, seen, edit = gain_of(pose)
        if gain > best["gain"]:
            best.update(gain=gain, pose=pose, seen=seen, edit=edit)
        return -gain

    simplex = np.zeros((6, 5))
    simplex[1:4, :3] = np.eye(3) * settings.step_m
    simplex[4, 3] = settings.step_deg
    simplex[5, 4] = -settings.step_deg if pitch0 - settings.step_deg >= -90.0 else settings.step_deg
    minimize(loss, np.zeros(5), method="Nelder-Mead",
             options={"initial_simplex": simplex, "maxfev": settings.max_evaluations,
                      "xatol": 0.1, "fatol": settings.min_gain})
    if best["pose"] is None:
        return None
    edit = best["edit"]
    if edit is None:  # scored on some points: check it on every point
        edit = evaluator.try_edit(remove=(slot,), add=(best["pose"],), add_seen=(best["seen"],))
        if capped_gain(edit, evaluator, settings.cap) <= settings.min_gain:
            return None
    return evaluator.apply(edit)[0]


def adjust_views(evaluator: IncrementalEvaluator, slots: list[int], settings: AdjustSettings,
                 safety: SafetyChecker, constraints: FlightConstraints, check_canceled,
                 max_sweeps: int, budget: Budget | None = None, on_sweep=None,
                 on_view=None) -> list[int]:
    """Sweeps of :func:`adjust_view` over ``slots`` until no view improves, ``max_sweeps`` or
    the budget ends; returns the slots the views hold afterwards. ``on_sweep(sweep)`` is
    called after each sweep, ``on_view(sweep)`` after each view searched (progress feedback;
    sweeps count from 1)."""
    budget = budget or Budget()
    slots = list(slots)
    for sweep in range(max_sweeps):
        improved = 0
        for index, slot in enumerate(slots):
            if budget.expired():
                return slots
            moved = adjust_view(evaluator, slot, settings, safety, constraints, check_canceled)
            if moved is not None:
                slots[index] = moved
                improved += 1
            if on_view is not None:
                on_view(sweep + 1)
        if on_sweep is not None:
            on_sweep(sweep + 1)
        if improved == 0:
            break
    return slots
