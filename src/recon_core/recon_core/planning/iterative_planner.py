"""The paper's planner (section 5.2): each iteration samples points where the predicted
reconstructability is low, adds views around them, eliminates redundant views (Zhou 2020)
and adjusts the new ones (Smith 2018), until the target or the budget is reached. An
iteration that leaves the points farther from the target (summed reconstructability, each
point counted up to the target) is undone, so the plan never gets worse.

Adaptive point sampling: point j is drawn with probability proportional to
``mean over its k nearest points q (itself included) of exp(-d_q) / R_q``, d_q in metres, the
paper's Prob_{p_j}; R_q is floored at 1 % of the target so unseen points are finite.

Adaptive view initialisation: M_m candidate positions x_j + d u, u uniform in the hemisphere
of the normal n_j and d uniform in the view distance range, aimed at x_j, kept when safe,
looking level or down and seeing x_j; the best M_b by the paper's score
``dot(v_m - x_j, n_j) * min_{v in V_v} dot(v_m - x_j, v - x_j)`` are added. Read literally the
second factor grows as a candidate lines up with an existing view, the opposite of the stated
aim ("further away from the existing viewpoints"); we read both factors on unit directions and
the second as an angular separation: ``score = (u . n_j) * min_{v in V_v} (1 - u . u_v)``, with
u_v the unit direction from x_j to existing view v that sees p_j (the factor is 1 when no view
sees it yet).

Three departures from the paper, for the photogrammetry chain that judges the plans (README,
"Planners"), all parameters:

* A regular start: with an image budget, ``initial_grid_share`` of it goes to a nadir
  lawn-mower (Smith 2018's start) before the first iteration, so that the tie points and the
  stereo pairs of the reconstruction have a regular backbone; the iterations then add views
  where the predicted reconstructability is low. Measured on the held-out industrial_0 scene
  (Box proxy, 120 images, learned predictor, 150 s): F-score 0.392 without it, 0.585 with
  half the budget in the grid, 0.870 with 70 % at Smith's safe height, 0.882 at the flight
  altitude (0.885 after the chain's dense-range fix). The grid does most of that work there:
  Smith's nadir lawn-mower alone, 99 images with no adjustment, scores 0.880. On the Den Haag
  block this planner with the learned predictor was the best plan, 0.913 with 120 images
  (docs/planner_tables_history.md, made with the weights shipped before 2026-12-22).
* Stereo partners: the chain's dense stage matches rectified pairs whose optical axes and
  triangulation angle are small, and keeps a point only where two pairs agree; isolated views,
  which the paper's score favours, reconstruct next to nothing (same scene and predictor:
  F 0.069 with the paper's single views, which stopped at 60 images; 0.392 with
  two partners each and the budget used, 116 images). Each added view therefore comes with
  ``stereo_partners`` views rotated by multiples of ``partner_angle_deg`` about its point
  (about the vertical through the point; about the East axis for views looking nearly
  straight down), aimed at it and kept when flyable.
* Using the budget: with an image budget, reaching the target does not end the planning
  (the plans are compared at equal budgets); the target rises by ``target_growth`` instead,
  and the iterations go on (once the budget is full, each one trades views for better ones)
  until they or the time limit run out.

Re-planning in flight (``PlanRequest.flown``, ``initial``): the photos taken stay in the
evaluator as fixed views (counted in the predictions and the budget, never removed or moved),
the rest of the mission replaces the grid start, and the iterations improve that rest; only
the rest is returned.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from recon_core.geometry.camera import ViewSet
from recon_core.geometry.frames import look_at
from recon_core.planning.evaluation import IncrementalEvaluator, Pose
from recon_core.planning.optimise import (
    AdjustSettings,
    adjust_views,
    eliminate_redundant,
    pose_from,
    target_for,
)
from recon_core.planning.pipeline import (
    PlanningContext,
    PlanRequest,
    Progress,
    poses_of,
    register_planner,
    search_budget,
)
from recon_core.planning.smith_planner import nadir_lawn_mower, safe_height
from recon_core.planning.zhou_planner import flyable_aims

MAX_CANDIDATES_PER_ITERATION = 1_000_000
"""Candidate views drawn in one iteration (the default 60 x 24 is 1,440): their positions,
safety and occlusion tests are held at once, about 1 KB each."""


@dataclass
class IterativeConfig:
    """Parameters of the paper's iterative planner."""

    points_per_iteration: int = 60
    """N: sample points drawn each iteration as the optimisation target."""
    candidates_per_point: int = 24
    """M_m: random candidate views in the hemisphere around each drawn point."""
    views_per_point: int = 1
    """M_b: best candidates added per drawn point."""
    neighbours: int = 8
    """|P_n|: nearest sample points averaged in the sampling probability."""
    min_view_distance: float = 20.0
    """Nearest candidate view to its point (m)."""
    max_view_distance: float = 45.0
    """Farthest candidate view from its point (m)."""
    max_iterations: int = 30
    """Most iterations."""
    target: float = 0.0
    """Stop when the 10th percentile of the predicted reconstructability reaches this; also
    the elimination threshold. 0 = the predictor's default."""
    adjust_evaluations: int = 15
    """Simplex evaluations per new view in the adjustment (0 = no adjustment)."""
    adjust_step_m: float = 5.0
    """Initial simplex step in position (m)."""
    adjust_step_deg: float = 15.0
    """Initial simplex step in heading and pitch (degrees)."""
    adjust_on_drawn: bool = True
    """Score the adjustment's candidate poses on the iteration's drawn points and their
    neighbours only, as the paper's iteration acts on its drawn points (section 5.2), checking
    the best pose on every point it affects before applying it; false scores all affected
    points. With the learned predictor, scoring all made the adjustment 85 % of a plan's time."""
    time_limit_s: float = 0.0
    """Wall-clock limit of the whole plan (s), from the request to the scored tour: the search
    stops in time to leave the tour and the final scoring inside it (planning.pipeline.
    search_budget). 0 = none."""
    work_limit_points: int = 0
    """Work limit of the search: points the predictor scores after the start's views (a
    point counts once each time it is scored); no new step starts after it. 0 = none. Unlike
    the time limit it does not depend on the machine or its load: the same request gives the
    same views (their tour order comes from a time-limited solver)."""
    seed: int = 0
    """Random seed of the point and candidate sampling (plans are repeatable)."""
    stereo_partners: int = 2
    """Views added beside each initial view for the dense stereo (module docstring); 0 =
    the paper's single views."""
    partner_angle_deg: float = 12.0
    """Angle about the point between an initial view and its nearest partner (degrees)."""
    initial_grid_share: float = 0.7
    """Share of the image budget given to a nadir lawn-mower before the first iteration
    (Smith 2018's start, at ``initial_grid_altitude`` or Smith's safe height above the
    proxy if higher, with the densest overlap within that share), a
    regular backbone for the photogrammetry (module docstring); 0 = start from no views, as
    the paper does. Without an image budget there is no grid."""
    initial_grid_altitude: float = 0.0
    """Altitude of that lawn-mower (m, map z); 0 = the oblique grid's flight altitude (the
    CLI's --altitude, view_planner's flight_altitude parameter)."""
    target_growth: float = 1.25
    """With an image budget, the factor the target grows by each time the 10th percentile
    reaches it; 1 = stop at the target."""

    def validate(self) -> None:
        counts = (self.points_per_iteration, self.candidates_per_point, self.views_per_point,
                  self.neighbours, self.max_iterations)
        if min(counts) < 1:
            raise ValueError("points_per_iteration, candidates_per_point, views_per_point, "
                             "neighbours and max_iterations must be >= 1")
        if self.views_per_point > self.candidates_per_point:
            raise ValueError("views_per_point cannot exceed candidates_per_point")
        if self.points_per_iteration * self.candidates_per_point > MAX_CANDIDATES_PER_ITERATION:
            raise ValueError(f"points_per_iteration x candidates_per_point is over "
                             f"{MAX_CANDIDATES_PER_ITERATION:,} candidate views per iteration, each "
                             "tested for safety and visibility at once")
        if not 0 < self.min_view_distance <= self.max_view_distance:
            raise ValueError("need 0 < min_view_distance <= max_view_distance")
        if min(self.target, self.time_limit_s, self.adjust_evaluations, self.work_limit_points) < 0:
            raise ValueError("target, time_limit_s, adjust_evaluations and work_limit_points must "
                             "be >= 0")
        if self.adjust_step_m <= 0 or self.adjust_step_deg <= 0:
            raise ValueError("adjust_step_m and adjust_step_deg must be positive")
        if self.stereo_partners < 0 or not 0 < self.partner_angle_deg < 90:
            raise ValueError("stereo_partners must be >= 0 and partner_angle_deg in (0, 90)")
        if self.target_growth < 1:
            raise ValueError("target_growth must be >= 1")
        if not 0 <= self.initial_grid_share < 1:
            raise ValueError("initial_grid_share must be in [0, 1)")
        if self.initial_grid_altitude < 0:
            raise ValueError("initial_grid_altitude must be >= 0 (0 = the flight altitude)")


def sampling_probability(values: np.ndarray, neighbour_index: np.ndarray,
                         neighbour_distance: np.ndarray, floor: float) -> np.ndarray:
    """The paper's Prob_{p_j}, normalised to sum to 1 (see the module docstring)."""
    inverse = 1.0 / np.maximum(values, floor)
    weight = (inverse[neighbour_index] * np.exp(-neighbour_distance)).mean(axis=1)
    return weight / weight.sum()


def initial_views(evaluator: IncrementalEvaluator, context: PlanningContext, request: PlanRequest,
                  config: IterativeConfig, selected: np.ndarray, rng: np.random.Generator
                  ) -> list[Pose]:
    """M_b scored views around each selected point, each with its stereo partners (see the
    module docstring)."""
    points = evaluator.points[selected]
    normals = evaluator.normals[selected]
    m = config.candidates_per_point
    directions = rng.normal(size=(len(selected), m, 3))
    directions /= np.linalg.norm(directions, axis=2, keepdims=True)
    facing = np.einsum("smk,sk->sm", directions, normals)
    directions *= np.where(facing < 0, -1.0, 1.0)[..., None]  # into the normal's hemisphere
    distance = rng.uniform(config.min_view_distance, config.max_view_distance, (len(selected), m))
    positions = points[:, None] + distance[..., None] * directions
    flat_targets = np.repeat(points, m, axis=0)
    ok = flyable_aims(context, flat_targets, positions.reshape(-1, 3), request.constraints,
                      np.repeat(normals, m, axis=0)).reshape(len(selected), m)
    point, slot = evaluator.pairs()
    chosen = []
    for row, index in enumerate(selected):
        if not ok[row].any():
            continue
        u = directions[row]
        score = u @ normals[row]
        existing = evaluator.view_set(list(slot[point == index]))
        if len(existing):
            to_views = existing.positions - points[row]
            to_views /= np.linalg.norm(to_views, axis=1, keepdims=True)
            score = score * (1.0 - u @ to_views.T).min(axis=1)
        score[~ok[row]] = -np.inf
        for best in np.argsort(-score)[:config.views_per_point]:
            if np.isfinite(score[best]):
                chosen.append((positions[row, best], points[row], normals[row]))
    if not chosen:
        return []
    positions, targets, target_normals = (np.array(column) for column in zip(*chosen))
    if config.stereo_partners:
        offsets = [sign * step * config.partner_angle_deg
                   for step in range(1, config.stereo_partners // 2 + 2) for sign in (1, -1)]
        partners = np.concatenate([stereo_partner(positions, targets, angle)
                                   for angle in offsets[:config.stereo_partners]])
        partner_targets = np.tile(targets, (config.stereo_partners, 1))
        ok = flyable_aims(context, partner_targets, partners, request.constraints,
                          np.tile(target_normals, (config.stereo_partners, 1)))
        positions = np.concatenate([positions, partners[ok]])
        targets = np.concatenate([targets, partner_targets[ok]])
    return [Pose(position, look_at(position, target)) for position, target in zip(positions, targets)]


def stereo_partner(positions: np.ndarray, targets: np.ndarray, angle_deg: float) -> np.ndarray:
    """``positions`` rotated by ``angle_deg`` about their targets: about the vertical through
    each target, or about the East axis where a view looks within 25 degrees of straight down
    (there a turn about the vertical barely moves it)."""
    offset = positions - targets
    unit = offset / np.linalg.norm(offset, axis=1, keepdims=True)
    axes = np.where((unit[:, 2] > np.cos(np.radians(25.0)))[:, None], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    return targets + Rotation.from_rotvec(np.radians(angle_deg) * axes).apply(offset)


def points_to_draw(config: IterativeConfig, max_images: int, num_views: int) -> int:
    """N, and with an image budget no more points than the images left take (each point
    brings its views and their partners), or a tenth of the budget once it is full: adding
    far more than the budget only for the elimination to take them out again costs time
    without changing the outcome much."""
    if not max_images:
        return config.points_per_iteration
    per_point = config.views_per_point * (1 + config.stereo_partners)
    room = max(max_images - num_views, int(np.ceil(0.1 * max_images)))
    return max(1, min(config.points_per_iteration, int(np.ceil(room / per_point))))


@register_planner("iterative", "the paper's planner (section 5.2): adaptive point sampling "
                  "and view initialisation, elimination and adjustment, iterated",
                  IterativeConfig, fits_budget=True, replans=True)
def plan_iterative(context: PlanningContext, request: PlanRequest, config: IterativeConfig,
                   progress: Progress) -> ViewSet:
    constraints = request.constraints
    evaluator = context.evaluator(request.predictor, request.camera, progress.check_canceled)
    target = target_for(request.predictor, config.target)
    rng = np.random.default_rng(config.seed)
    neighbours = min(config.neighbours, len(evaluator.points))
    distance, neighbour_index = cKDTree(evaluator.points).query(evaluator.points, k=neighbours)
    distance = distance.reshape(len(evaluator.points), -1)
    neighbour_index = neighbour_index.reshape(len(evaluator.points), -1)
    settings = AdjustSettings(config.adjust_step_m, config.adjust_step_deg,
                              config.adjust_evaluations, target, min_gain=0.01)
    scoring_started = time.monotonic()
    flown = len(evaluator.add(poses_of(request.flown)))  # slots 0 .. flown-1, never edited

    def movable(slots) -> list[int]:
        return [slot for slot in slots if slot >= flown]

    if request.initial is not None:
        evaluator.add(poses_of(request.initial))
        progress.report_values(1, evaluator)
    elif config.initial_grid_share and constraints.max_images:
        wanted = config.initial_grid_altitude or request.grid.flight_altitude
        altitude = min(max(safe_height(context, constraints), wanted), constraints.max_altitude)
        grid = nadir_lawn_mower(context, request.camera, altitude, 0.6,
                                int(config.initial_grid_share * constraints.max_images),
                                context.safety, constraints, fill_budget=True)
        evaluator.add([pose_from(position, 0.0, -90.0) for position in grid.positions])
        progress.report_values(1, evaluator)
    # the time counts from the request; the work from here, as smith2018's and zhou2020's
    # count from their start's views
    budget = search_budget(config.time_limit_s, config.work_limit_points, evaluator, context, request,
                           progress, time.monotonic() - scoring_started, len(evaluator))
    first = progress.last_iteration + 1
    for iteration in range(first, first + config.max_iterations):
        progress.check_canceled()
        before = evaluator.snapshot()
        probability = sampling_probability(evaluator.values, neighbour_index, distance,
                                           0.01 * target)
        count = min(points_to_draw(config, constraints.max_images, len(evaluator)),
                    int(np.count_nonzero(probability)))
        selected = rng.choice(len(probability), size=count, replace=False, p=probability)
        poses = initial_views(evaluator, context, request, config, selected, rng)
        progress.check_canceled()
        new_slots = evaluator.add(poses)
        touched = np.zeros(len(evaluator.points), dtype=bool)
        touched[selected] = True
        def step(_=None, iteration=iteration):
            progress.report_values_throttled(iteration, evaluator)

        eliminate_redundant(evaluator, target, 0, progress.check_canceled, budget,
                            slots=movable(evaluator.views_seeing(touched)), on_removed=step)
        if constraints.max_images and len(evaluator) > constraints.max_images:
            eliminate_redundant(evaluator, target, constraints.max_images,
                                progress.check_canceled, budget, slots=movable(evaluator.slots),
                                on_removed=step)
        if config.adjust_evaluations:
            alive = set(evaluator.slots)
            drawn = np.zeros(len(evaluator.points), dtype=bool)
            drawn[neighbour_index[selected].ravel()] = True
            adjust_views(evaluator, [s for s in new_slots if s in alive],
                         dataclasses.replace(settings, scored=drawn if config.adjust_on_drawn else None),
                         context.safety, constraints, progress.check_canceled, 1, budget,
                         on_view=step)
        if np.minimum(evaluator.values, target).sum() < np.minimum(before[3], target).sum():
            evaluator.restore(before)  # keep only iterations that bring points nearer the target
        progress.report_values(iteration, evaluator)
        if budget.expired():
            break
        if np.percentile(evaluator.values, 10) >= target:
            if not constraints.max_images or config.target_growth == 1:
                break
            target *= config.target_growth
            settings = dataclasses.replace(settings, cap=target)
    return evaluator.view_set(movable(evaluator.slots))
