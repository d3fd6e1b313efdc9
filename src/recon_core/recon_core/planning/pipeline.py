"""The planning pipeline: planner proposal -> safety filter -> budget -> safe tour -> scores."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, wait
from dataclasses import dataclass, field

import numpy as np
import trimesh
from shapely import contains_xy
from shapely.geometry import Polygon

from recon_core.errors import PlanningError, PlanningErrorCode, PredictionError
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical
from recon_core.geometry.sampling import SamplePoints
from recon_core.geometry.visibility import RayCaster, VisibilityConfig
from recon_core.planning.constraints import (
    CLIMB_MARGIN_M,
    FlightConstraints,
    SafetyChecker,
    SafetyReport,
    flight_path,
    flown_path,
    safe_takeoff_point,
)
from recon_core.planning.evaluation import IncrementalEvaluator, Pose
from recon_core.planning.oblique import ObliqueGridConfig
from recon_core.planning.optimise import Budget, eliminate_redundant, target_for
from recon_core.planning.parameters import build_config
from recon_core.planning.tour import TourConfig, order_viewpoints, tour_length
from recon_core.prediction.predictors import (
    PREDICTORS,
    Predictor,
    PredictorOptions,
    bind_preflight,
    make_predictor,
)


@dataclass
class PlanRequest:
    """Everything a planner is asked to respect."""

    camera: CameraModel
    planner: str = "oblique"
    """Registry name of the planner."""
    predictor: str = "smith"
    """Registry name of the predictor that guides and scores the plan."""
    constraints: FlightConstraints = field(default_factory=FlightConstraints)
    grid: ObliqueGridConfig = field(default_factory=ObliqueGridConfig)
    """The oblique planner's parameters (``parameters`` override them by name)."""
    parameters: dict[str, object] = field(default_factory=dict)
    """The planner's parameters by name (its registered dataclass documents them); the rest
    keep their defaults."""
    home: np.ndarray | None = None
    """Take-off and landing point of the tour in map metres, on the ground; its take-off
    climb must be clear of the proxy. None: the open ground nearest the map origin
    (:func:`with_takeoff_home`)."""
    tour: TourConfig = field(default_factory=TourConfig)
    photo_time_s: float = 2.0
    """Time spent at each viewpoint (stop, settle the gimbal, expose), for time estimates."""
    flown: ViewSet | None = None
    """Re-planning in flight: the views already photographed. They count in the predictions
    and in ``max_images``, and are never moved, removed or returned."""
    initial: ViewSet | None = None
    """Re-planning in flight: the rest of the mission, the plan to improve (instead of a
    planner's own start)."""
    start: np.ndarray | None = None
    """Re-planning in flight: where the vehicle is. The tour starts there (the leg to the
    first view is checked like every other) and still ends at ``home``."""
    max_mission_views: int = 0
    """Most viewpoints one mission may hold (the bridge's item limit; 0 = none). A ceiling,
    not a budget to fill as ``max_images`` is: a plan over it is cut down to it, the least
    harmful views first, by a planner that fits a budget, and refused (NO_FEASIBLE_PLAN) from
    one that does not."""
    max_leg_m: float = 0.0
    """Longest straight leg of the flight path the bridge accepts (its max_leg_m; 0 = none):
    a plan with a longer one is refused (NO_FEASIBLE_PLAN) instead of at upload."""

    @property
    def replanning(self) -> bool:
        return self.flown is not None or self.initial is not None or self.start is not None


@dataclass
class PlanningContext:
    """The proxy a planner works on and the in-process prediction it is guided by: one ray
    caster shared by visibility and safety, the sample points with normals, the predictors.
    The constraints and the budget are the goal's, so they travel in :class:`PlanRequest`:
    a context lives as long as its proxy and serves every goal planned on it."""

    mesh: trimesh.Trimesh
    samples: SamplePoints | None = None
    safety: SafetyChecker | None = None
    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    preflight: object | None = None
    """Pre-flight images (image_branch.PreflightImages) for predictors that take them
    (`learned_images`); None = those predictors are refused."""
    options: PredictorOptions = field(default_factory=PredictorOptions)
    """How the learned predictors run (weights files, device, batch size)."""
    loaded: dict[str, Predictor | Future] = field(default_factory=dict, repr=False)
    """The predictors made so far, by name (a Future while one is being made). Contexts given
    the same dict share them, so a new proxy or a re-plan's in-flight photos do not read the
    weights again."""

    def __post_init__(self):
        if self.safety is None and len(self.mesh.faces):  # an empty proxy is refused on use
            self.safety = SafetyChecker(self.mesh)

    @property
    def caster(self) -> RayCaster:
        return self.safety.caster

    def predictor(self, name: str, check: Callable[[], None] | None = None) -> Predictor:
        """The predictor ``name``, made on first use. With ``check`` (a cancel check) it is
        made in a thread and ``check`` runs every 0.1 s meanwhile: the learned predictors'
        first load (torch and the weights) takes seconds, and a cancel must not wait for it.
        A load left so goes on in the background, and the next goal takes its predictor."""
        if name not in PREDICTORS:
            raise PlanningError(PlanningErrorCode.UNKNOWN_PREDICTOR,
                                f"unknown predictor {name!r}; available: {sorted(PREDICTORS)}")
        with _LOADING:  # goals at once share one load
            predictor = self.loaded.get(name)
            if predictor is None:
                predictor = self.loaded[name] = Future()
                threading.Thread(target=_make_into, args=(predictor, name, self.options),
                                 daemon=True, name=f"load {name}").start()
        if isinstance(predictor, Future):
            loading = predictor
            while check is not None and not loading.done():
                check()
                wait([loading], timeout=0.1)
            try:
                predictor = loading.result()
            except BaseException as error:
                with _LOADING:
                    if self.loaded.get(name) is loading:
                        del self.loaded[name]  # the next goal tries again (the file may be fixed)
                if isinstance(error, PredictionError):
                    raise PlanningError(PlanningErrorCode.PREDICTOR_FAILED, error.message) from None
                raise
            with _LOADING:
                if self.loaded.get(name) is loading:
                    self.loaded[name] = predictor
        if getattr(predictor, "uses_preflight", False) and self.preflight is None:
            raise PlanningError(PlanningErrorCode.PREDICTOR_FAILED,
                                f"{name} needs pre-flight images, and this planner holds none "
                                "(view_planner: preflight_dir; recon plan --preflight-dir)")
        return bind_preflight(predictor, self.preflight, self.caster)

    def evaluator(self, predictor: str, camera: CameraModel,
                  check: Callable[[], None] | None = None) -> IncrementalEvaluator:
        """An empty incremental evaluator over the sample points; ``check`` (e.g.
        Progress.check_canceled) is called between the parts of its large edits."""
        if self.samples is None or len(self.samples) == 0:
            raise PlanningError(PlanningErrorCode.NO_PROXY,
                                "the proxy has no sample points to plan for (empty proxy?)")
        return IncrementalEvaluator(self.samples.positions, self.samples.normals, camera,
                                    self.caster, self.predictor(predictor, check), self.visibility,
                                    check)


_LOADING = threading.Lock()
"""Guards every context's ``loaded`` dict while a predictor is looked up, started or dropped."""


def _make_into(future: Future, name: str, options: PredictorOptions) -> None:
    """make_predictor(name, options) into ``future``: its predictor, or the error it raised."""
    try:
        future.set_result(make_predictor(name, options))
    except BaseException as error:  # handed to whoever waits on the future
        future.set_exception(error)


FEEDBACK_PERIOD_S = 1.0
"""Least time between two feedback reports from inside one planner step."""


class Progress:
    """Feedback and cancellation for long planners; callers subclass or pass callables.
    ``report(iteration, num_views, mean, p10)`` gets the predicted reconstructability's mean
    and 10th percentile over the sample points (0 where a planner has none)."""

    def __init__(self, report: Callable[[int, int, float, float], None] | None = None,
                 canceled: Callable[[], bool] | None = None):
        self._report = report
        self._canceled = canceled
        self.last_iteration = 0
        self._evaluator: IncrementalEvaluator | None = None
        self._reported_at = -np.inf
        self.started: float | None = None
        """time.monotonic() when plan_acquisition took the request: the planners' time
        limits count from it."""

    @property
    def points_scored(self) -> int:
        """Points scored so far by the evaluator the planner reports from (0 before any)."""
        return self._evaluator.points_predicted if self._evaluator is not None else 0

    def report(self, iteration: int, num_views: int, mean: float = 0.0, p10: float = 0.0) -> None:
        self.last_iteration = iteration
        if self._report is not None:
            self._report(iteration, num_views, mean, p10)

    def report_values(self, iteration: int, evaluator: IncrementalEvaluator) -> None:
        self._evaluator = evaluator
        values = evaluator.values
        self.report(iteration, len(evaluator), float(values.mean()),
                    float(np.percentile(values, 10)))
        self._reported_at = time.monotonic()

    def report_values_throttled(self, iteration: int, evaluator: IncrementalEvaluator) -> None:
        """report_values, at most every FEEDBACK_PERIOD_S: called inside a long step (an
        elimination of hundreds of views, a sweep of adjustments), so a client sees the view
        count and the values move instead of one report at the end."""
        if time.monotonic() - self._reported_at >= FEEDBACK_PERIOD_S:
            self.report_values(iteration, evaluator)

    def is_canceled(self) -> bool:
        return self._canceled is not None and bool(self._canceled())

    def check_canceled(self) -> None:
        if self.is_canceled():
            raise PlanningError(PlanningErrorCode.CANCELED, "planning canceled")


@dataclass(frozen=True)
class PlannerEntry:
    name: str
    description: str
    plan: Callable[[PlanningContext, PlanRequest, object, Progress], ViewSet]
    """plan(context, request, config, progress) -> proposed views."""
    config_type: type = ObliqueGridConfig
    """The dataclass of the planner's parameters."""
    fits_budget: bool = False
    """True for planners that plan within max_images and the flight time (the pipeline then
    trims to the flight time by removing the least useful views); False for fixed patterns,
    which are refused when over the budget."""
    replans: bool = False
    """True for planners that re-plan in flight (they honour ``PlanRequest.flown`` and
    ``initial``)."""


PLANNERS: dict[str, PlannerEntry] = {}


def register_planner(name: str, description: str, config_type: type = ObliqueGridConfig,
                     fits_budget: bool = False, replans: bool = False):
    def decorate(fn):
        if name in PLANNERS:
            raise ValueError(f"planner {name!r} registered twice")
        PLANNERS[name] = PlannerEntry(name, description, fn, config_type, fits_budget, replans)
        return fn
    return decorate


class StageTimer:
    """``with timer("name"):`` adds the block's wall time to ``seconds["name"]`` (PlanResult.
    stage_seconds); a stage that never ran is 0."""

    def __init__(self):
        self.seconds = {"planner": 0.0, "tour": 0.0, "trim": 0.0, "scoring": 0.0}

    @contextlib.contextmanager
    def __call__(self, stage: str):
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - started


LEG_TIMING_VIEWS = 200
"""The start's first views whose legs time the leg check for the tour's reserve."""
RESERVE_MARGIN_SHARE = 0.01
"""Share of the time limit kept on top of the estimated finish, for what the estimate
misses (the 300 m bench goal's tour checks and scoring took 0.5 s more than estimated)."""


def search_budget(time_limit_s: float, work_limit_points: int, evaluator: IncrementalEvaluator,
                  context: PlanningContext, request: PlanRequest, progress: Progress,
                  start_scoring_s: float, start_views: int) -> Budget:
    """The search's Budget. ``time_limit_s`` bounds the whole plan from the request
    (``progress.started``; now when a planner runs alone), so the search stops early enough
    to leave what follows it inside the limit: the tour (its legs checked up front, timed
    here on the start's own legs, and its time limit) and the final scoring of the plan,
    timed per view as the start's scoring (``start_scoring_s`` for ``start_views`` views),
    both for as many views as the image budget (the start's count without one). The work
    limit counts from now."""
    final_views = request.constraints.max_images or start_views
    per_view_s = start_scoring_s / start_views if start_views else 0.0
    positions = evaluator.view_set(evaluator.slots[:LEG_TIMING_VIEWS]).positions
    checked = time.monotonic()
    context.safety.legs_ok(positions[:-1], positions[1:], request.constraints)
    per_leg_s = (time.monotonic() - checked) / max(1, len(positions) - 1)
    upfront_legs = (request.tour.safe_leg_neighbours + 2) * final_views
    reserve = request.tour.time_limit_s + per_leg_s * upfront_legs + per_view_s * final_views
    reserve += RESERVE_MARGIN_SHARE * time_limit_s
    return Budget.starting_now(time_limit_s, evaluator, work_limit_points, progress.started, reserve)


def poses_of(views: ViewSet | None) -> list[Pose]:
    return [] if views is None else [Pose(p, r) for p, r in zip(views.positions, views.rotations)]


def flown_count(request: PlanRequest) -> int:
    return 0 if request.flown is None else len(request.flown)


def planner_config(request: PlanRequest):
    """The requested planner's parameters: its defaults (the oblique grid: ``request.grid``)
    with ``request.parameters`` set by name; ValueError on a bad one."""
    entry = PLANNERS[request.planner]
    base = request.grid if entry.config_type is ObliqueGridConfig else None
    return build_config(entry.config_type, request.parameters, base, request.planner)


@dataclass
class PlanResult:
    views: ViewSet
    """The viewpoints in flying order."""
    path: np.ndarray
    """The path flown (constraints.flown_path): home, straight up to the first viewpoint's
    altitude, the viewpoints in order, back at the last one's altitude above home, home; a
    re-plan's starts at the vehicle's position instead of the climb. ``path[0]`` is where it
    takes off (or continues), ``path[-1]`` home."""
    path_length_m: float
    flight_time_s: float
    proposed: int
    """Viewpoints the planner proposed before the safety filter."""
    dropped_unsafe: int
    """Proposed viewpoints left out: those breaking a constraint, and those no safe leg of
    the tour reaches (:func:`reachable_tour`)."""
    planning_time_s: float
    climb_views: int = 0
    """Viewpoints added above two views whose straight leg would pass a building."""
    values: np.ndarray | None = None
    """Predicted reconstructability of each sample point for the plan (None without samples)."""
    points_scored: int = 0
    """Points the planner's predictor scored while planning, its start's views included (a
    ``work_limit_points`` bounds what follows the start); the trimming to the flight time and
    the final scores are not counted. 0 for planners that score nothing, as the grid."""
    covered_fraction: float | None = None
    """Share of the sample points that two or more of the plan's views see, the least a point
    needs to be reconstructed (with a re-plan's photos taken); None without samples. A budget
    too small for the scene shows here: a plan is refused only when it is 0."""
    stage_seconds: dict[str, float] = field(default_factory=dict)
    """Wall time of the main stages of planning_time_s (the rest: checks and the take-off
    site): ``planner`` (the planner, its start's views to its proposal), ``tour`` (every tour
    solved, with its leg checks and climbs), ``trim`` (cutting a plan back to its budget,
    e.g. after the tour's climbs over buildings, which count as images) and ``scoring`` (the
    final prediction)."""

    @property
    def mean_reconstructability(self) -> float:
        return float(self.values.mean()) if self.values is not None and len(self.values) else 0.0

    @property
    def p10_reconstructability(self) -> float:
        if self.values is None or not len(self.values):
            return 0.0
        return float(np.percentile(self.values, 10))


SAFETY_CHUNK = 1024
"""Viewpoints safety-checked between two cancel checks (~0.1 s of work)."""
FLIGHT_TIME_ROUNDS = 6
"""Times a plan over the flight time, or over the image budget with its climbs, is trimmed
and toured again before giving up."""


def _check_safety(safety: SafetyChecker, positions: np.ndarray, constraints: FlightConstraints,
                  progress: Progress) -> SafetyReport:
    """The safety check in chunks, so that a cancel is honoured quickly on large plans."""
    reports = []
    for start in range(0, max(len(positions), 1), SAFETY_CHUNK):
        progress.check_canceled()
        reports.append(safety.check(positions[start:start + SAFETY_CHUNK], constraints))
    return SafetyReport.concatenate(reports)


def check_planner_defaults(defaults: dict) -> None:
    """ValueError unless ``defaults`` maps registered planner names to parameters each of them
    takes (a node's planner_parameters, refused at start, not by the goals that use them)."""
    for name, values in defaults.items():
        if name not in PLANNERS:
            raise ValueError(f"planner_parameters names planner {name!r}; registered: {sorted(PLANNERS)}")
        if not isinstance(values, dict):
            raise ValueError(f"planner_parameters for {name!r} is not a mapping of names to values")
        build_config(PLANNERS[name].config_type, values, planner=name)


def validate_request(request: PlanRequest):
    """Everything about a request that needs no proxy (names, constraints, a re-plan's
    fields, the planner's parameters), so that a caller can refuse a bad goal before it waits
    for one; PlanningError on the first fault. Returns the planner's configuration."""
    if request.planner not in PLANNERS:
        raise PlanningError(PlanningErrorCode.UNKNOWN_PLANNER,
                            f"unknown planner {request.planner!r}; available: {sorted(PLANNERS)}")
    if request.predictor not in PREDICTORS:
        raise PlanningError(PlanningErrorCode.UNKNOWN_PREDICTOR,
                            f"unknown predictor {request.predictor!r}; available: "
                            f"{sorted(PREDICTORS)}")
    constraints = request.constraints
    if not constraints.min_altitude < constraints.max_altitude:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                            f"altitude band [{constraints.min_altitude}, "
                            f"{constraints.max_altitude}] is empty")
    if constraints.speed <= 0 or constraints.min_distance_to_proxy < 0:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                            "speed must be positive and min_distance_to_proxy non-negative")
    if (min(constraints.max_images, constraints.max_flight_time_s, request.max_mission_views,
            request.max_leg_m) < 0 or not math.isfinite(request.max_leg_m)):
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                            "max_images, max_flight_time_s, max_mission_views and max_leg_m must "
                            "be finite and >= 0 (0 = no limit)")
    if request.replanning:
        if not PLANNERS[request.planner].replans:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                f"planner {request.planner!r} does not re-plan in flight; these do: "
                                f"{sorted(n for n, e in PLANNERS.items() if e.replans)}")
        if request.start is None or not np.all(np.isfinite(request.start)):
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                "a re-plan needs the vehicle's position (start), finite")
        for name, views in (("flown", request.flown), ("initial", request.initial)):
            if views is not None and not np.all(np.isfinite(views.positions)):
                raise PlanningError(PlanningErrorCode.INVALID_REQUEST, f"{name} views contain NaN or inf")
        if constraints.max_images and flown_count(request) >= constraints.max_images:
            raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                                f"the {flown_count(request)} photos taken use the whole budget of "
                                f"{constraints.max_images} images")
    try:
        return planner_config(request)
    except ValueError as error:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None


def _validate_home(request: PlanRequest, context: PlanningContext) -> None:
    """A finite home inside the geofence whose take-off climb (its first metres, or up to
    min_altitude) is clear: checked before any planning work."""
    constraints = request.constraints
    home = np.asarray(request.home, dtype=float).reshape(-1)
    if home.shape != (3,) or not np.all(np.isfinite(home)):
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST, "home must be a finite (x, y, z) position")
    if constraints.geofence and not contains_xy(Polygon(constraints.geofence), home[0], home[1]):
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                            f"home {np.round(home, 1).tolist()} lies outside the geofence")
    if not request.replanning:
        bottom = home + [0.0, 0.0, constraints.min_distance_to_proxy + CLIMB_MARGIN_M]
        top = bottom + [0.0, 0.0, max(constraints.min_altitude - bottom[2], 1.0)]
        if not context.safety.legs_ok(bottom, top, dataclasses.replace(constraints, geofence=[]))[0]:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST, _blocked_takeoff(home, constraints))


def _blocked_takeoff(home: np.ndarray, constraints: FlightConstraints) -> str:
    return (f"the take-off climb from home {np.round(home, 1).tolist()} passes within "
            f"{constraints.min_distance_to_proxy} m of the proxy or through it: give a home on "
            "open ground (planning.constraints.safe_takeoff_point finds one)")


def climb_over(start: np.ndarray, end: np.ndarray, context: PlanningContext,
               constraints: FlightConstraints) -> np.ndarray | None:
    """Two positions above ``start`` and ``end`` at the proxy's top plus the clearance, so
    that start -> up -> across -> down -> end keeps the clearance; None when that height is
    over the altitude band or a vertical leg is blocked (an overhang)."""
    top = float(context.mesh.bounds[1][2]) + constraints.min_distance_to_proxy + 1.0
    height = max(top, constraints.min_altitude)
    if height > constraints.max_altitude:
        return None
    above = np.array([[start[0], start[1], height], [end[0], end[1], height]])
    if not context.safety.viewpoints_ok(above, constraints).all():
        return None
    legs = np.array([start, above[0], above[1]]), np.array([above[0], above[1], end])
    if not context.safety.legs_ok(*legs, constraints).all():
        return None
    return above


class UnreachableView(PlanningError):
    """A leg of the tour that no order avoids and no climb fixes; ``view`` (an index into the
    views given) is the end with fewer safe legs to the others."""

    def __init__(self, view: int, message: str):
        super().__init__(PlanningErrorCode.NO_FEASIBLE_PLAN, message)
        self.view = view


MAX_UNREACHABLE_SHARE = 0.1
"""Largest share of a plan's views that may be dropped as unreachable before the plan fails."""


def reachable_tour(views: ViewSet, context: PlanningContext, request: PlanRequest,
                   progress: Progress) -> tuple[ViewSet, np.ndarray, int]:
    """:func:`safe_tour`, dropping a view that no safe leg reaches (one in a pocket between
    buildings under the altitude ceiling) and ordering again, for up to MAX_UNREACHABLE_SHARE
    of the views. Returns the ordered views, the rows of the climbs added and the views
    dropped."""
    dropped = 0
    while True:
        try:
            ordered, climbs = safe_tour(views, context, request, progress)
            return ordered, climbs, dropped
        except UnreachableView as error:
            if dropped + 1 > MAX_UNREACHABLE_SHARE * (len(views) + dropped) or len(views) <= 1:
                raise
            views = views.subset(np.delete(np.arange(len(views)), error.view))
            dropped += 1


def safe_tour(views: ViewSet, context: PlanningContext, request: PlanRequest,
              progress: Progress) -> tuple[ViewSet, np.ndarray]:
    """The views in a tour whose every leg keeps the clearance, as the mission bridge checks
    it (planning.constraints.flight_path): the solver routes around buildings, and a leg no
    order avoids gets two nadir views above its ends (a climb over the buildings). The legs
    from above home to the first view and from the last back above home count too, and the
    take-off climb at home must be clear (PlanningError otherwise). Returns the views and
    the rows of the climbs added."""
    constraints = request.constraints
    home = np.asarray(request.home, dtype=float).reshape(3)

    def legs_ok(starts, ends):
        progress.check_canceled()
        return context.safety.legs_ok(starts, ends, constraints)

    start = None if request.start is None else np.asarray(request.start, dtype=float).reshape(1, 3)
    order = order_viewpoints(views.positions, home if start is None else start[0], request.tour,
                             should_stop=progress.is_canceled, legs_ok=legs_ok, end=home,
                             takeoff=start is None)
    progress.check_canceled()
    views = views.subset(order)
    positions = views.positions
    chain = _legs_flown(positions, request)
    offset = 1
    bad = np.nonzero(~legs_ok(chain[:-1], chain[1:]))[0]
    if len(bad) == 0:
        return _clear_takeoff(views, home, request, context), np.zeros(0, dtype=np.int64)
    nadir = gimbal_to_optical(0.0, -90.0)
    new_positions, new_rotations, begin = [], [], 0
    for leg in bad:
        above = climb_over(chain[leg], chain[leg + 1], context, constraints)
        if above is None:
            ends = np.array([end - offset for end in (leg, leg + 1)
                             if offset <= end < offset + len(positions)])
            others = [np.delete(positions, end, axis=0) for end in ends]
            reachable = [int(legs_ok(np.repeat(positions[end:end + 1], len(rest), axis=0), rest).sum())
                         for end, rest in zip(ends, others)]
            raise UnreachableView(
                int(order[ends[int(np.argmin(reachable))]]),
                f"no safe route from {np.round(chain[leg], 1).tolist()} to "
                f"{np.round(chain[leg + 1], 1).tolist()}: a climb over the proxy is blocked "
                f"or above max_altitude {constraints.max_altitude} m")
        cut = leg + 1 - offset  # the climb goes before this view
        new_positions += [positions[begin:cut], above]
        new_rotations += [views.rotations[begin:cut], np.stack([nadir, nadir])]
        begin = cut
    new_positions.append(positions[begin:])
    new_rotations.append(views.rotations[begin:])
    first_rows = np.cumsum([len(part) for part in new_positions])[:-1:2]  # each climb's first
    views = ViewSet(np.vstack(new_positions), np.concatenate(new_rotations), views.camera)
    return (_clear_takeoff(views, home, request, context),
            np.sort(np.concatenate([first_rows, first_rows + 1])))


def _legs_flown(positions: np.ndarray, request: PlanRequest) -> np.ndarray:
    """The chain of points whose legs the tour flies: from above home at the first view's
    height (in the air: from the vehicle, ``request.start``), the views, back to above home
    at the last one's height."""
    home = np.asarray(request.home, dtype=float).reshape(3)
    start = request.start
    begin = [home[0], home[1], positions[0, 2]] if start is None else np.reshape(start, 3)
    return np.vstack([begin, positions, [home[0], home[1], positions[-1, 2]]])


def _clear_takeoff(views: ViewSet, home: np.ndarray, request: PlanRequest,
                   context: PlanningContext) -> ViewSet:
    """``views``, once the take-off climb at home to the first view's height is found clear
    (a re-plan in the air has none)."""
    if request.start is None:
        climb = flight_path(views.positions, home, request.constraints.min_distance_to_proxy)[:2]
        if not context.safety.legs_ok(climb[:1], climb[1:],
                                      dataclasses.replace(request.constraints, geofence=[]))[0]:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                _blocked_takeoff(home, request.constraints))
    return views


def _over_the_mission(views: int, cap: int) -> str:
    return (f"the plan needs {views} viewpoints, over the {cap} one mission may hold (the bridge's "
            "max_items): give an optimising planner max_images, a sparser grid, or split it into "
            "sorties (recon plan --battery-minutes)")


def _flight_time(views: ViewSet, request: PlanRequest) -> tuple[np.ndarray, float, float]:
    """The path flown (constraints.flown_path: the take-off climb and the landing included,
    as the bridge flies them), its length and the estimated flight time."""
    path = flown_path(views.positions, request.home, request.start)
    length = tour_length(path)
    return path, length, length / request.constraints.speed + request.photo_time_s * len(views)


TRIM_CANDIDATES_PER_VIEW = 8
"""Views tested per view a trim removes (at least TRIM_MIN_CANDIDATES): those whose points
the most other views also see (see _likely_redundant)."""
TRIM_MIN_CANDIDATES = 32


def _trim(views: ViewSet, keep: int, context: PlanningContext, request: PlanRequest,
          progress: Progress, pinned: np.ndarray | None = None,
          deadline: float = math.inf) -> tuple[np.ndarray, IncrementalEvaluator]:
    """The rows of ``views`` to keep, in their order: every ``pinned`` row (the climbs over
    buildings) and the ``keep`` others whose removal costs least in predicted
    reconstructability (the min-max elimination run past its threshold, next to the views
    already flown); and the evaluator that holds them with the flown views, which the plan's
    scoring reuses. Only the likeliest views are tested (TRIM_CANDIDATES_PER_VIEW), and the
    testing stops at ``deadline`` (time.monotonic()): the views still over then go most
    redundant first by what is known, so a trim of the 300 m goal plan after its tour's
    climb no longer tests all 800 views with the learned predictor (20 s, README
    "Benchmarks")."""
    evaluator = context.evaluator(request.predictor, request.camera, progress.check_canceled)
    evaluator.add(poses_of(request.flown))
    slots = np.asarray(evaluator.add(poses_of(views)), dtype=np.int64)
    movable = np.delete(slots, [] if pinned is None else pinned)
    surplus = len(movable) - keep
    if surplus > 0:
        tested = max(TRIM_MIN_CANDIDATES, TRIM_CANDIDATES_PER_VIEW * surplus)
        eliminate_redundant(evaluator, target_for(request.predictor, 0.0), len(evaluator) - surplus,
                            progress.check_canceled, Budget(deadline=deadline),
                            slots=_likely_redundant(evaluator, movable)[:tested],
                            remove_redundant=False)
    return np.nonzero(np.isin(slots, evaluator.slots))[0], evaluator


def _likely_redundant(evaluator: IncrementalEvaluator, slots: np.ndarray) -> list[int]:
    """``slots``, likeliest to go without loss first: a view that sees nothing, then by how
    many views see the view's least-seen point, most first (a point seen by two views needs
    both), then by how many see its points on average."""
    per_point = evaluator.views_per_point()
    counts = [per_point[evaluator.seen_by(slot)] for slot in slots]
    weakest = np.array([c.min() if len(c) else np.inf for c in counts])
    mean = np.array([c.mean() if len(c) else np.inf for c in counts])
    return [int(slots[i]) for i in np.lexsort((-mean, -weakest))]


def with_takeoff_home(request: PlanRequest, context: PlanningContext) -> PlanRequest:
    """``request`` with a home: its own, or the open ground nearest the map origin (inside
    the geofence: nearest the fence's own central point when the origin lies outside it) from
    which the climb to ``max_altitude`` is clear (planning.constraints.safe_takeoff_point)."""
    if request.home is not None:
        return request
    constraints = request.constraints
    near = (0.0, 0.0)
    if constraints.geofence and not contains_xy(Polygon(constraints.geofence), 0.0, 0.0):
        centre = Polygon(constraints.geofence).representative_point()
        near = (centre.x, centre.y)
    home = safe_takeoff_point(context.safety, constraints.min_distance_to_proxy,
                              constraints.max_altitude, near=near, geofence=constraints.geofence)
    if home is None:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"no open ground with a clear climb within 200 m of {list(near)}"
                            + (" inside the geofence" if constraints.geofence else "")
                            + ": give the take-off point (home)")
    return dataclasses.replace(request, home=home)


def plan_acquisition(context: PlanningContext, request: PlanRequest,
                     progress: Progress | None = None) -> PlanResult:
    """Run the requested planner and make its proposal flyable."""
    started = time.perf_counter()
    progress = progress or Progress()
    progress.started = time.monotonic()
    config = validate_request(request)
    if len(context.mesh.faces) == 0:
        raise PlanningError(PlanningErrorCode.NO_PROXY, "the proxy is empty (no faces)")
    entry = PLANNERS[request.planner]
    request = with_takeoff_home(request, context)
    _validate_home(request, context)
    constraints = request.constraints
    images_left = constraints.max_images - flown_count(request) if constraints.max_images else 0
    if constraints.max_images == 1:  # with a photo taken, validate_request refused it already
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            "max_images 1 leaves one image, and a point is reconstructed only "
                            "from two views or more")
    stages = StageTimer()
    try:
        with stages("planner"):
            proposal = entry.plan(context, request, config, progress)
    except ValueError as error:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None
    except PredictionError as error:  # e.g. pre-flight maps too large for learned_images
        raise PlanningError(PlanningErrorCode.PREDICTOR_FAILED,
                            f"{request.predictor} ({error.code.name}): {error.message}") from None
    progress.check_canceled()

    report = _check_safety(context.safety, proposal.positions, constraints, progress)
    views = proposal.subset(np.nonzero(report.ok)[0])
    if len(proposal) == 0:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"planner {request.planner!r} proposed no viewpoints")
    if len(views) == 0:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"all {len(proposal)} proposed viewpoints violate the constraints "
                            f"(first: {'; '.join(report.reasons(0))})")
    # A trim tests views until the planner's time limit (less the margin), then cuts at once.
    time_limit_s = getattr(config, "time_limit_s", 0.0)
    trim_deadline = (progress.started + time_limit_s * (1.0 - RESERVE_MARGIN_SHARE) if time_limit_s
                     else math.inf)
    if constraints.max_images and len(views) > images_left:
        if not entry.fits_budget:
            raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                                f"the plan needs {len(views)} images, over max_images "
                                f"{constraints.max_images}: lower the overlap or fly higher")
        with stages("trim"):
            views = views.subset(_trim(views, images_left, context, request, progress,
                                       deadline=trim_deadline)[0])
    cap = request.max_mission_views
    if cap and len(views) > cap:
        if not entry.fits_budget:
            raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN, _over_the_mission(len(views), cap))
        with stages("trim"):
            views = views.subset(_trim(views, cap, context, request, progress,
                                       deadline=trim_deadline)[0])
    # What one flight may hold: the budget's images left, and the mission's ceiling.
    limit = min([n for n in (images_left, cap) if n], default=0)
    progress.check_canceled()

    with stages("tour"):
        ordered, climbs, unreachable = reachable_tour(views, context, request, progress)
    path, length, flight_time = _flight_time(ordered, request)
    scored = None  # an evaluator that holds the flown views and `ordered`, once a trim made one
    for _ in range(FLIGHT_TIME_ROUNDS):
        # The climbs over buildings are photos too, and the tour is what takes the time: a
        # planner that plans within the budget gives up views until the toured plan fits.
        over_images = bool(limit) and len(ordered) > limit
        over_time = bool(constraints.max_flight_time_s) and flight_time > constraints.max_flight_time_s
        movable = len(ordered) - len(climbs)
        if not (over_images or over_time) or not entry.fits_budget or movable <= 1:
            break
        keep = movable - 1
        if over_images:
            keep = min(keep, movable - (len(ordered) - limit))
        if over_time:
            keep = min(keep, int(movable * 0.95 * constraints.max_flight_time_s / flight_time))
        with stages("trim"):
            kept, scored = _trim(ordered, max(1, keep), context, request, progress, climbs,
                                 trim_deadline)
        # Views left out of a tour leave a tour: only the legs that join their neighbours
        # are new, so the order (and its climbs) stays when those keep the clearance too.
        shorter, kept_climbs = ordered.subset(kept), np.isin(kept, climbs)
        legs = _legs_flown(shorter.positions, request)
        if context.safety.legs_ok(legs[:-1], legs[1:], constraints).all():
            ordered = _clear_takeoff(shorter, np.asarray(request.home, dtype=float), request, context)
            climbs = np.nonzero(kept_climbs)[0]
            path, length, flight_time = _flight_time(ordered, request)
            continue
        views, scored = shorter.subset(np.nonzero(~kept_climbs)[0]), None
        try:
            with stages("tour"):
                ordered, climbs, unreachable = reachable_tour(views, context, request, progress)
        except UnreachableView as error:  # say that it was the budget that left these views
            budget = " and ".join(
                ([f"at most {limit} images"] if over_images else [])
                + ([f"a flight time of at most {constraints.max_flight_time_s:.0f} s"]
                   if over_time else []))
            raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                                f"the budget ({budget}) leaves {len(views)} of the views, and "
                                f"{error.message}") from None
        path, length, flight_time = _flight_time(ordered, request)
    if constraints.max_flight_time_s and flight_time > constraints.max_flight_time_s:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"estimated flight time {flight_time:.0f} s is over the limit of "
                            f"{constraints.max_flight_time_s:.0f} s")
    if cap and len(ordered) > cap:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            _over_the_mission(len(ordered), cap) + f" ({len(climbs)} climbs over buildings)")
    if constraints.max_images and len(ordered) > images_left:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"the plan needs {len(ordered)} images with the {len(climbs)} climbs "
                            f"over buildings, over max_images {constraints.max_images}"
                            + (f" less the {flown_count(request)} taken" if request.flown else ""))
    _check_leg_lengths(ordered, request)
    with stages("scoring"):
        values, triangulated = _scored(context, request, ordered, progress, scored)
    if triangulated == 0:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"the plan's {len(ordered)} images see no sample point from two views, "
                            "so nothing of the scene would be reconstructed"
                            + (f" (max_images {constraints.max_images})" if constraints.max_images else ""))
    result = PlanResult(ordered, path, length, flight_time, len(proposal),
                        int(len(proposal) - report.ok.sum()) + unreachable,
                        time.perf_counter() - started, len(climbs), values, progress.points_scored,
                        None if triangulated is None else triangulated / len(context.samples),
                        stages.seconds)
    progress.report(progress.last_iteration + 1, len(ordered), result.mean_reconstructability,
                    result.p10_reconstructability)
    return result


def _check_leg_lengths(ordered: ViewSet, request: PlanRequest) -> None:
    """NO_FEASIBLE_PLAN when a leg of the checked flight path (constraints.flight_path, as
    the bridge measures it) is over ``request.max_leg_m``."""
    if not request.max_leg_m:
        return
    path = flight_path(ordered.positions, request.home,
                       request.constraints.min_distance_to_proxy, request.start)
    legs = np.linalg.norm(np.diff(path, axis=0), axis=1)
    if len(legs) and legs.max() > request.max_leg_m:
        worst = int(legs.argmax())
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"leg {worst} of the flight path is {legs[worst]:.0f} m, over max_leg_m "
                            f"{request.max_leg_m:.0f} m (the bridge's limit): take off nearer the "
                            "area (home) or split it")


def score_views(context: PlanningContext, request: PlanRequest, views: ViewSet,
                progress: Progress) -> np.ndarray | None:
    """Predicted reconstructability of every sample point for a plan (with the views already
    flown); None without samples."""
    return _scored(context, request, views, progress)[0]


def _scored(context: PlanningContext, request: PlanRequest, views: ViewSet, progress: Progress,
            evaluator: IncrementalEvaluator | None = None) -> tuple[np.ndarray | None, int | None]:
    """:func:`score_views`, and how many sample points two or more of the views see (the
    least a point needs to be triangulated); (None, None) without samples. ``evaluator``:
    one that holds the flown views and ``views`` already (a trim's), used as it is."""
    if context.samples is None or len(context.samples) == 0:
        return None, None
    progress.check_canceled()
    if evaluator is None:
        evaluator = context.evaluator(request.predictor, request.camera, progress.check_canceled)
        try:
            evaluator.add(poses_of(request.flown) + poses_of(views))
        except PredictionError as error:
            raise PlanningError(PlanningErrorCode.PREDICTOR_FAILED, error.message) from None
    return evaluator.values.copy(), int(np.count_nonzero(evaluator.views_per_point() >= 2))
