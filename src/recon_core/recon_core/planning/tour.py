"""Order viewpoints into a short closed tour from a home position (OR-Tools routing)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2
from scipy.spatial.distance import cdist

COST_ROWS_PER_STEP = 256
"""Distance-matrix rows built between two stop checks."""


@dataclass
class TourConfig:
    """How hard the tour solver works."""

    time_limit_s: float = 1.0
    """Guided local search time after the first solution (s); bounds planning latency."""
    vertical_weight: float = 1.0
    """Scale of climbs and descents in the cost (>1 prefers level flight)."""


def tour_length(path: np.ndarray) -> float:
    """Length (m) of a polyline of 3D points."""
    path = np.asarray(path, dtype=float)
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def order_viewpoints(positions: np.ndarray, home: np.ndarray, config: TourConfig | None = None,
                     should_stop: Callable[[], bool] | None = None) -> np.ndarray:
    """Visiting order (indices into ``positions``) of a tour home -> all views -> home.

    Views at one position (a nadir and its obliques) form one station, visited in the order
    given; OR-Tools orders the stations on straight-line distances (millimetres), starting
    from the input order (the planner's own lawn-mower order) and improving it with guided
    local search within the time limit, or until ``should_stop()`` (polled by the solver)
    says to stop with the best order so far.
    """
    config = config or TourConfig()
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(positions) <= 1:
        return np.arange(len(positions))
    station_pos, first_index, station_of = np.unique(np.round(positions, 3), axis=0,
                                                     return_index=True, return_inverse=True)
    station_of = station_of.ravel()
    by_input = np.argsort(first_index)  # stations in the order the planner listed them
    nodes = np.vstack([np.asarray(home, dtype=float).reshape(1, 3), station_pos[by_input]])
    station_order = _solve(nodes, config, should_stop) if len(nodes) > 2 else np.array([0])
    stations = by_input[station_order]
    rank = np.empty(len(stations), dtype=np.int64)
    rank[stations] = np.arange(len(stations))
    return np.lexsort((np.arange(len(positions)), rank[station_of]))


def _solve(nodes: np.ndarray, config: TourConfig,
           should_stop: Callable[[], bool] | None = None) -> np.ndarray:
    """Order of nodes[1:] (as indices from 0) in a closed tour from nodes[0]; the input order
    when stopped before the search starts."""
    stop = should_stop or (lambda: False)
    input_order = np.arange(len(nodes) - 1)
    scaled = nodes * [1.0, 1.0, config.vertical_weight]
    cost: list[list[int]] = []
    for start in range(0, len(nodes), COST_ROWS_PER_STEP):  # ~0.5 s for 3,000 stations
        if stop():
            return input_order
        block = np.rint(1000.0 * cdist(scaled[start:start + COST_ROWS_PER_STEP], scaled))
        cost.extend(block.astype(np.int64).tolist())
    manager = pywrapcp.RoutingIndexManager(len(nodes), 1, 0)
    routing = pywrapcp.RoutingModel(manager)
    routing.SetArcCostEvaluatorOfAllVehicles(routing.RegisterTransitMatrix(cost))
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.local_search_metaheuristic = (
        routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH)
    params.time_limit.FromMilliseconds(max(1, int(1000 * config.time_limit_s)))
    routing.AddSearchMonitor(routing.solver().CustomLimit(stop))
    initial = routing.ReadAssignmentFromRoutes([list(range(1, len(nodes)))], True)
    solution = routing.SolveFromAssignmentWithParameters(initial, params)
    if solution is None:
        return input_order
    order, index = [], routing.Start(0)
    while not routing.IsEnd(index):
        node = manager.IndexToNode(index)
        if node != 0:
            order.append(node - 1)
        index = solution.Value(routing.NextVar(index))
    return np.asarray(order, dtype=np.int64)
