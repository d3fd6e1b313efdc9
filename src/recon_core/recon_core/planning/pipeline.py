"""The planning pipeline: planner proposal -> safety filter -> limits -> tour."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh

from recon_core.errors import PlanningError, PlanningErrorCode
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.sampling import SamplePoints
from recon_core.planning.constraints import FlightConstraints, SafetyChecker, SafetyReport
from recon_core.planning.oblique import ObliqueGridConfig
from recon_core.planning.tour import TourConfig, order_viewpoints, tour_length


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
    home: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Start and end of the tour in map metres."""
    tour: TourConfig = field(default_factory=TourConfig)
    photo_time_s: float = 2.0
    """Time spent at each viewpoint (stop, settle the gimbal, expose), for time estimates."""


@dataclass
class PlanningContext:
    """The proxy a planner works on."""

    mesh: trimesh.Trimesh
    samples: SamplePoints | None = None
    safety: SafetyChecker | None = None

    def __post_init__(self):
        if self.safety is None:
            self.safety = SafetyChecker(self.mesh)


class Progress:
    """Feedback and cancellation for long planners; callers subclass or pass callables."""

    def __init__(self, report: Callable[[int, int], None] | None = None,
                 canceled: Callable[[], bool] | None = None):
        self._report = report
        self._canceled = canceled

    def report(self, iteration: int, num_views: int) -> None:
        if self._report is not None:
            self._report(iteration, num_views)

    def is_canceled(self) -> bool:
        return self._canceled is not None and bool(self._canceled())

    def check_canceled(self) -> None:
        if self.is_canceled():
            raise PlanningError(PlanningErrorCode.CANCELED, "planning canceled")


@dataclass(frozen=True)
class PlannerEntry:
    name: str
    description: str
    plan: Callable[[PlanningContext, PlanRequest, Progress], ViewSet]


PLANNERS: dict[str, PlannerEntry] = {}


def register_planner(name: str, description: str):
    def decorate(fn):
        if name in PLANNERS:
            raise ValueError(f"planner {name!r} registered twice")
        PLANNERS[name] = PlannerEntry(name, description, fn)
        return fn
    return decorate


@dataclass
class PlanResult:
    views: ViewSet
    """The viewpoints in flying order."""
    path: np.ndarray
    """(V + 2, 3) home, the viewpoints in order, home."""
    path_length_m: float
    flight_time_s: float
    proposed: int
    """Viewpoints the planner proposed before the safety filter."""
    dropped_unsafe: int
    planning_time_s: float


SAFETY_CHUNK = 1024
"""Viewpoints safety-checked between two cancel checks (~0.1 s of work)."""


def _check_safety(safety: SafetyChecker, positions: np.ndarray, constraints: FlightConstraints,
                  progress: Progress) -> SafetyReport:
    """The safety check in chunks, so that a cancel is honoured quickly on large plans."""
    reports = []
    for start in range(0, max(len(positions), 1), SAFETY_CHUNK):
        progress.check_canceled()
        reports.append(safety.check(positions[start:start + SAFETY_CHUNK], constraints))
    return SafetyReport.concatenate(reports)


def plan_acquisition(context: PlanningContext, request: PlanRequest,
                     progress: Progress | None = None) -> PlanResult:
    """Run the requested planner and make its proposal flyable."""
    started = time.perf_counter()
    progress = progress or Progress()
    if request.planner not in PLANNERS:
        raise PlanningError(PlanningErrorCode.UNKNOWN_PLANNER,
                            f"unknown planner {request.planner!r}; available: {sorted(PLANNERS)}")
    constraints = request.constraints
    if not constraints.min_altitude < constraints.max_altitude:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                            f"altitude band [{constraints.min_altitude}, "
                            f"{constraints.max_altitude}] is empty")
    if constraints.speed <= 0 or constraints.min_distance_to_proxy < 0:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                            "speed must be positive and min_distance_to_proxy non-negative")
    try:
        proposal = PLANNERS[request.planner].plan(context, request, progress)
    except ValueError as error:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None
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
    if constraints.max_images and len(views) > constraints.max_images:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"the plan needs {len(views)} images, over max_images "
                            f"{constraints.max_images}: lower the overlap or fly higher")
    progress.check_canceled()

    home = np.asarray(request.home, dtype=float).reshape(3)
    order = order_viewpoints(views.positions, home, request.tour, should_stop=progress.is_canceled)
    progress.check_canceled()
    views = views.subset(order)
    path = np.vstack([home, views.positions, home])
    length = tour_length(path)
    flight_time = length / constraints.speed + request.photo_time_s * len(views)
    if constraints.max_flight_time_s and flight_time > constraints.max_flight_time_s:
        raise PlanningError(PlanningErrorCode.NO_FEASIBLE_PLAN,
                            f"estimated flight time {flight_time:.0f} s is over the limit of "
                            f"{constraints.max_flight_time_s:.0f} s")
    progress.report(1, len(views))
    return PlanResult(views, path, length, flight_time, len(proposal),
                      int(len(proposal) - report.ok.sum()), time.perf_counter() - started)
