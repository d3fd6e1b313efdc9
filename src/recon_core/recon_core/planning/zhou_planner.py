"""Zhou et al. 2020, "Offsite aerial path planning for efficient urban scene reconstruction":
a dense initialisation, one view along each (thinned) sample point's normal at the view
distance aimed at the point, then min-max elimination of the most redundant view while every
affected point stays above the threshold. Guided by any registered predictor."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from recon_core.geometry.camera import ViewSet
from recon_core.geometry.frames import look_at
from recon_core.planning.constraints import FlightConstraints
from recon_core.planning.evaluation import Pose
from recon_core.planning.optimise import eliminate_redundant, target_for
from recon_core.planning.pipeline import (
    PlanningContext,
    PlanRequest,
    Progress,
    register_planner,
    search_budget,
)

MAX_PUSH_STEPS = 100
"""Most steps a view is pushed out along its normal (the default 30 m / 5 m is 6)."""


@dataclass
class Zhou2020Config:
    """Parameters of the Zhou 2020 planner."""

    view_distance: float = 30.0
    """Distance from a sample point to its initial view, along the normal (m)."""
    init_spacing: float = 6.0
    """One initial view per cube of this side (m) of sample points; 0 = one per sample
    point (dense, slow on large scenes)."""
    push_step_m: float = 5.0
    """A view inside or too near the proxy moves out along the normal by this step (m)."""
    max_push_m: float = 30.0
    """Farthest a view is pushed beyond the view distance before it is dropped (m)."""
    target: float = 0.0
    """Threshold every point must keep when a view is removed; 0 = the predictor's default."""
    time_limit_s: float = 0.0
    """Wall-clock limit of the whole plan (s), from the request to the scored tour, dense start
    included: the elimination stops in time to leave the tour and the final scoring inside it
    (planning.pipeline.search_budget). 0 = none. The dense start is one step, so a limit
    shorter than it is overrun by it; after the limit the views over the image budget go in
    one step (planning.optimise.eliminate_redundant)."""
    work_limit_points: int = 0
    """Work limit of the elimination: points the predictor scores after the dense start (a
    point counts once each time it is scored); no new step starts after it (the image budget
    is still met). 0 = none. Unlike the time limit it does not depend on the machine or its
    load: the same request gives the same views (their tour order comes from a time-limited
    solver)."""

    def validate(self) -> None:
        if self.view_distance <= 0 or self.push_step_m <= 0:
            raise ValueError("view_distance and push_step_m must be positive")
        if self.max_push_m > MAX_PUSH_STEPS * self.push_step_m:
            raise ValueError(f"max_push_m / push_step_m is over {MAX_PUSH_STEPS} pushes (each tests "
                             "every view still pending)")
        if min(self.init_spacing, self.max_push_m, self.target, self.time_limit_s,
               self.work_limit_points) < 0:
            raise ValueError("init_spacing, max_push_m, target, time_limit_s and "
                             "work_limit_points must be >= 0")


def thin_points(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of one point per cube of side ``spacing`` (all of them for spacing 0)."""
    if spacing <= 0:
        return np.arange(len(points))
    _, first = np.unique(np.floor(points / spacing).astype(np.int64), axis=0, return_index=True)
    return np.sort(first)


def flyable_aims(context: PlanningContext, targets: np.ndarray, positions: np.ndarray,
                 constraints: FlightConstraints, target_normals: np.ndarray) -> np.ndarray:
    """True where a camera at ``positions`` aimed at ``targets`` is safe, looks level or down
    (a gimbal cannot look up) and sees its target (no occlusion)."""
    ok = positions[:, 2] >= targets[:, 2] - 1e-6
    ok[ok] = context.safety.viewpoints_ok(positions[ok], constraints)
    if ok.any():
        origins = targets[ok] + context.visibility.occlusion_offset * target_normals[ok]
        rays = positions[ok] - origins
        length = np.linalg.norm(rays, axis=1)
        ok[np.nonzero(ok)[0][context.caster.occluded(origins, rays / length[:, None],
                                                     length)]] = False
    return ok


def normal_views(context: PlanningContext, point_index: np.ndarray, config: Zhou2020Config,
                 constraints: FlightConstraints, check_canceled=lambda: None) -> list[Pose]:
    """A view per point along its normal at the view distance, aimed at it, pushed out of
    obstacles and up into the altitude band; points with no such view get none.
    ``check_canceled`` is called before each push (each tests every pending view)."""
    points = context.samples.positions[point_index]
    normals = context.samples.normals[point_index]
    pending = np.arange(len(points))
    chosen = np.full((len(points), 3), np.nan)
    distance = config.view_distance
    while len(pending) and distance <= config.view_distance + config.max_push_m + 1e-9:
        check_canceled()
        positions = points[pending] + distance * normals[pending]
        positions[:, 2] = np.maximum(positions[:, 2], constraints.min_altitude)
        ok = flyable_aims(context, points[pending], positions, constraints, normals[pending])
        chosen[pending[ok]] = positions[ok]
        pending = pending[~ok]
        distance += config.push_step_m
    found = np.nonzero(np.isfinite(chosen[:, 0]))[0]
    return [Pose(chosen[i], look_at(chosen[i], points[i])) for i in found]


@register_planner("zhou2020", "Zhou et al. 2020: dense views along point normals, min-max "
                  "elimination of redundant views guided by the predictor", Zhou2020Config,
                  fits_budget=True)
def plan_zhou2020(context: PlanningContext, request: PlanRequest, config: Zhou2020Config,
                  progress: Progress) -> ViewSet:
    constraints = request.constraints
    evaluator = context.evaluator(request.predictor, request.camera, progress.check_canceled)
    poses = normal_views(context, thin_points(context.samples.positions, config.init_spacing),
                         config, constraints, progress.check_canceled)
    progress.check_canceled()
    scoring_started = time.monotonic()
    evaluator.add(poses)
    progress.report_values(1, evaluator)
    budget = search_budget(config.time_limit_s, config.work_limit_points, evaluator, context, request,
                           progress, time.monotonic() - scoring_started, len(poses))
    # Iteration 1 is the dense start, 2 the elimination (reported as it goes).
    eliminate_redundant(evaluator, target_for(request.predictor, config.target),
                        constraints.max_images, progress.check_canceled, budget,
                        on_removed=lambda: progress.report_values_throttled(2, evaluator))
    progress.report_values(2, evaluator)
    return evaluator.view_set()
