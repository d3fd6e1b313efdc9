"""Smith et al. 2018, "Aerial path planning for urban scene reconstruction": a nadir
lawn-mower at a safe height, then each view in turn searched by downhill simplex
(Nelder-Mead) over position, heading and pitch, keeping a move when the predicted
reconstructability of the points it affects rises. Guided by any registered predictor."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.planning.constraints import FlightConstraints, SafetyChecker
from recon_core.planning.oblique import ObliqueGridConfig, grid_stations
from recon_core.planning.optimise import AdjustSettings, adjust_views, pose_from, target_for
from recon_core.planning.pipeline import (
    PlanningContext,
    PlanRequest,
    Progress,
    register_planner,
    search_budget,
)


@dataclass
class Smith2018Config:
    """Parameters of the Smith 2018 planner."""

    initial_altitude: float = 0.0
    """Height of the initial nadir lawn-mower (m above the map origin); 0 = the proxy's top
    plus the minimum clearance plus 10 m, at least the lowest allowed altitude."""
    initial_overlap: float = 0.6
    """Forward and side overlap of the initial nadir images (0..1); the spacing grows when
    the grid would exceed max_images."""
    fill_budget: bool = True
    """With an image budget (max_images), raise the initial overlap in steps of 0.05 (up to
    0.95) while the grid stays within the budget, so that the planner is compared with the
    others at the images it may use; false keeps ``initial_overlap``."""
    target: float = 0.0
    """Reconstructability a point needs; the objective counts each point up to it, so views
    move to where they are needed. 0 = the predictor's default."""
    step_m: float = 6.0
    """Initial simplex step in position (m)."""
    step_deg: float = 20.0
    """Initial simplex step in heading and pitch (degrees)."""
    evaluations_per_view: int = 40
    """Most objective evaluations of one view's simplex search."""
    sample_points: int = 0
    """Points a candidate pose is scored on (a fixed random sample of those it affects; the
    best pose is checked on all before it is applied); 0 = all, as Smith et al. score. A few
    hundred cut the learned predictor's cost per evaluation in proportion."""
    max_sweeps: int = 4
    """Most passes over all views; a pass in which no view improves ends the search."""
    min_gain: float = 0.01
    """Smallest rise of the objective that counts as an improvement."""
    time_limit_s: float = 0.0
    """Wall-clock limit of the whole plan (s), from the request to the scored tour: the search
    stops in time to leave the tour and the final scoring inside it (planning.pipeline.
    search_budget). 0 = none."""
    work_limit_points: int = 0
    """Work limit of the search: points the predictor scores after the start's views (a
    point counts once each time it is scored); no new step starts after it. 0 = none. Unlike
    the time limit it does not depend on the machine or its load: the same request gives the
    same views (their tour order comes from a time-limited solver)."""

    def validate(self) -> None:
        if not 0.0 <= self.initial_overlap < 1.0:
            raise ValueError(f"initial_overlap must be in [0, 1), got {self.initial_overlap}")
        if self.step_m <= 0 or self.step_deg <= 0 or self.evaluations_per_view < 1:
            raise ValueError("step_m, step_deg and evaluations_per_view must be positive")
        if min(self.max_sweeps, self.time_limit_s, self.target, self.sample_points,
               self.work_limit_points) < 0:
            raise ValueError("max_sweeps, time_limit_s, target, sample_points and "
                             "work_limit_points must be >= 0")


def safe_height(context: PlanningContext, constraints: FlightConstraints, above_m: float = 10.0
                ) -> float:
    """Above every building by the clearance plus ``above_m``, inside the altitude band."""
    top = float(context.mesh.bounds[1][2]) + constraints.min_distance_to_proxy + above_m
    return float(np.clip(top, constraints.min_altitude, constraints.max_altitude))


def nadir_lawn_mower(context: PlanningContext, camera: CameraModel, altitude: float,
                     overlap: float, max_views: int, safety: SafetyChecker,
                     constraints: FlightConstraints, fill_budget: bool = False) -> ViewSet:
    """Safe nadir views on a lawn-mower grid over the proxy, at most ``max_views`` (0 = any);
    ``fill_budget``: the densest grid (overlap from ``overlap`` up to 0.95) within it."""
    ground = float(context.mesh.bounds[0][2])
    height = altitude - ground
    if height <= 0:
        raise ValueError(f"initial altitude {altitude} m is not above the proxy's ground")

    def safe_grid(current: float) -> np.ndarray:
        grid = ObliqueGridConfig(altitude, current, current, margin=0.0)
        stations, _, _ = grid_stations(context.mesh.bounds[:, :2], camera, height, grid)
        positions = np.column_stack([stations, np.full(len(stations), altitude)])
        return positions[safety.viewpoints_ok(positions, constraints)]

    if max_views and fill_budget:
        while overlap + 0.05 <= 0.95 and len(safe_grid(overlap + 0.05)) <= max_views:
            overlap += 0.05
    spacing_scale = 1.0
    while True:
        current = max(1.0 - (1.0 - overlap) * spacing_scale, 0.0)
        positions = safe_grid(current)
        if not max_views or len(positions) <= max_views or current == 0.0:
            break
        spacing_scale *= 1.15
    positions = positions[:max_views] if max_views else positions
    rotation = pose_from(positions[0] if len(positions) else np.zeros(3), 0.0, -90.0).rotation
    return ViewSet(positions, np.tile(rotation, (len(positions), 1, 1)), camera)


@register_planner("smith2018", "Smith et al. 2018: nadir lawn-mower, then per-view "
                  "Nelder-Mead adjustment guided by the predictor", Smith2018Config,
                  fits_budget=True)
def plan_smith2018(context: PlanningContext, request: PlanRequest, config: Smith2018Config,
                   progress: Progress) -> ViewSet:
    constraints = request.constraints
    altitude = config.initial_altitude or safe_height(context, constraints)
    initial = nadir_lawn_mower(context, request.camera, altitude, config.initial_overlap,
                               constraints.max_images, context.safety, constraints,
                               fill_budget=config.fill_budget)
    if len(initial) == 0:
        return initial
    evaluator = context.evaluator(request.predictor, request.camera, progress.check_canceled)
    scoring_started = time.monotonic()
    slots = evaluator.add([pose_from(p, 0.0, -90.0) for p in initial.positions])
    scoring_s = time.monotonic() - scoring_started
    progress.report_values(1, evaluator)
    settings = AdjustSettings(config.step_m, config.step_deg, config.evaluations_per_view,
                              target_for(request.predictor, config.target), config.min_gain,
                              config.sample_points)
    budget = search_budget(config.time_limit_s, config.work_limit_points, evaluator, context, request,
                           progress, scoring_s, len(slots))
    adjust_views(evaluator, slots, settings, context.safety, constraints,
                 progress.check_canceled, config.max_sweeps, budget,
                 on_sweep=lambda sweep: progress.report_values(1 + sweep, evaluator),
                 on_view=lambda sweep: progress.report_values_throttled(sweep, evaluator))
    return evaluator.view_set()
