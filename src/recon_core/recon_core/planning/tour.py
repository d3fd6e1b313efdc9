"""Order viewpoints into a short closed tour from a home position (OR-Tools routing), with
every leg between consecutive viewpoints clear of the proxy."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

COST_ROWS_PER_STEP = 256
"""Distance-matrix rows built between two stop checks."""
FIRST_SOLVE_SHARE = 0.6
"""Share of the tour's time limit that the first solve searches; the rest is for the
leg-check rounds, whose solves start from the last order and need only remove its unsafe
legs."""
POLISH_MIN_SHARE = 0.1
"""The last tour is searched on with the time left when at least this share of the limit is."""


@dataclass
class TourConfig:
    """How hard the tour solver works."""

    time_limit_s: float = 1.0
    """Time for the tour's solves and the leg checks between them (s), after the legs
    checked up front (``safe_leg_neighbours`` + 2 per station; 1 s for 800 stations on the
    300 m bench block). The first solve searches FIRST_SOLVE_SHARE of it, each solve after a
    round of leg checks (``safe_leg_rounds``) half of what is left then, and the last tour is
    searched on with the rest: the rounds share the limit instead of taking it each (with
    2 s, that block's tour took 6.9 s and 26.5 s when they did; README, "Benchmarks"). Its
    800 stations: 12.5 km and one unsafe leg left (a climb) with 2 s, 11.0-11.2 km with 6 s."""
    vertical_weight: float = 1.0
    """Scale of climbs and descents in the cost (>1 prefers level flight)."""
    safe_leg_neighbours: int = 8
    """Legs from each station to this many nearest stations are checked for clearance up
    front; any other leg costs the penalty until a solution uses it and it is checked."""
    safe_leg_rounds: int = 8
    """Times the tour is solved again after checking the unchecked legs of the last solution
    (each round checks only the legs of one tour, not all pairs)."""
    unsafe_leg_penalty_m: float = 100_000.0
    """Cost added to a leg that is unchecked or passes through or too near the proxy, so the
    solver takes it only when no checked safe order exists."""


def tour_length(path: np.ndarray) -> float:
    """Length (m) of a polyline of 3D points."""
    path = np.asarray(path, dtype=float)
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


LegCheck = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""legs_ok(starts, ends) -> True per leg that keeps the clearance."""


def order_viewpoints(positions: np.ndarray, home: np.ndarray, config: TourConfig | None = None,
                     should_stop: Callable[[], bool] | None = None,
                     legs_ok: LegCheck | None = None, end: np.ndarray | None = None,
                     takeoff: bool = True) -> np.ndarray:
    """Visiting order (indices into ``positions``) of a tour home -> all views -> home, or,
    with ``end``, home -> all views -> end (a re-plan in the air starts where the vehicle is).

    Views at one position (a nadir and its obliques) form one station, visited in the order
    given; OR-Tools orders the stations on straight-line distances (millimetres), starting
    from the input order (the planner's own lawn-mower order) and improving it with guided
    local search within the time limit, or until ``should_stop()`` (polled by the solver)
    says to stop with the best order so far.

    With ``legs_ok`` (a visibility graph built lazily): legs to the nearest stations are
    checked first; unchecked and unsafe legs cost ``unsafe_leg_penalty_m`` more; the unchecked
    legs a solution uses are checked and it is solved again (up to ``safe_leg_rounds`` times),
    so the tour routes around buildings where an order allows it.
    The legs from home and back are checked as they are flown (planning.constraints.flight_path):
    level at the station's height from above home (``takeoff``: home is on the ground and the
    vehicle climbs there first; else home is the vehicle's position in the air) and back to
    above ``end`` (or home); the vertical climb and descent themselves are the caller's to check.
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
    station_order = np.arange(len(nodes) - 1)
    if len(nodes) > 2:
        back = nodes[0] if end is None else np.asarray(end, dtype=float).reshape(3)
        leg_state = None if legs_ok is None else _neighbour_legs(nodes, config, legs_ok, takeoff, back)
        deadline = time.perf_counter() + config.time_limit_s
        share = 1.0 if leg_state is None else FIRST_SOLVE_SHARE
        for _ in range(1 + (config.safe_leg_rounds if leg_state is not None else 0)):
            station_order = _solve(nodes, share * max(0.0, deadline - time.perf_counter()), config,
                                   should_stop, None if leg_state is None else leg_state != SAFE,
                                   station_order, end)
            if leg_state is None or (should_stop is not None and should_stop()):
                break
            starts, ends = station_order[:-1] + 1, station_order[1:] + 1  # node ids
            unknown = leg_state[starts, ends] == UNKNOWN
            if not unknown.any():
                break  # nothing new to learn: every leg safe, or unsafe ones no order avoided
            verdict = np.where(legs_ok(nodes[starts[unknown]], nodes[ends[unknown]]), SAFE, UNSAFE)
            leg_state[starts[unknown], ends[unknown]] = verdict
            leg_state[ends[unknown], starts[unknown]] = verdict
            if np.all(leg_state[starts, ends] == SAFE) or time.perf_counter() >= deadline:
                break
            share = 0.5
        left = deadline - time.perf_counter()
        if (leg_state is not None and left > POLISH_MIN_SHARE * config.time_limit_s
                and not (should_stop is not None and should_stop())):
            # The time left shortens the tour with no more unchecked or unsafe legs than it
            # has: each costs unsafe_leg_penalty_m more, longer than a whole tour.
            station_order = _solve(nodes, left, config, should_stop, leg_state != SAFE,
                                   station_order, end)
    stations = by_input[station_order]
    rank = np.empty(len(stations), dtype=np.int64)
    rank[stations] = np.arange(len(stations))
    return np.lexsort((np.arange(len(positions)), rank[station_of]))


UNKNOWN, SAFE, UNSAFE = 0, 1, 2
"""What is known of the leg between two tour nodes."""


def _neighbour_legs(nodes: np.ndarray, config: TourConfig, legs_ok: LegCheck, takeoff: bool,
                    back: np.ndarray) -> np.ndarray:
    """(nodes, nodes) leg states (row: from, column: to) with the legs to each station's
    nearest stations checked at once (the legs a short tour mostly uses), and every leg from
    home (row 0) and back (column 0) as flown: level at the station's height."""
    state = np.zeros((len(nodes), len(nodes)), dtype=np.int8)
    stations = nodes[1:]
    starts = np.column_stack([np.broadcast_to(nodes[0, :2], (len(stations), 2)), stations[:, 2]]) \
        if takeoff else np.broadcast_to(nodes[0], stations.shape)
    state[0, 1:] = np.where(legs_ok(starts, stations), SAFE, UNSAFE)
    returns = np.column_stack([np.broadcast_to(back[:2], (len(stations), 2)), stations[:, 2]])
    state[1:, 0] = np.where(legs_ok(stations, returns), SAFE, UNSAFE)
    np.fill_diagonal(state, SAFE)
    k = min(config.safe_leg_neighbours, len(nodes) - 2)
    if k < 1:
        return state
    _, nearest = cKDTree(nodes[1:]).query(nodes[1:], k=k + 1)
    starts = np.repeat(np.arange(1, len(nodes)), k)
    ends = nearest[:, 1:].ravel() + 1
    verdict = np.where(legs_ok(nodes[starts], nodes[ends]), SAFE, UNSAFE)
    state[starts, ends] = verdict
    state[ends, starts] = np.maximum(state[ends, starts], verdict)  # unsafe either way wins
    return state


def _solve(nodes: np.ndarray, search_s: float, config: TourConfig,
           should_stop: Callable[[], bool] | None, penalised: np.ndarray | None,
           initial_order: np.ndarray, end: np.ndarray | None = None) -> np.ndarray:
    """Order of nodes[1:] (as indices from 0) in a closed tour from nodes[0], improved from
    ``initial_order`` by guided local search for ``search_s`` seconds; ``initial_order`` is
    returned when stopped before the search starts. Legs where ``penalised`` (nodes x nodes)
    is True cost ``unsafe_leg_penalty_m`` more. With ``end``, the way back to nodes[0] costs
    the distance to ``end`` instead: an open tour ending there."""
    stop = should_stop or (lambda: False)
    scale = np.array([1.0, 1.0, config.vertical_weight])
    scaled = nodes * scale
    cost: list[list[int]] = []
    penalty = int(round(1000.0 * config.unsafe_leg_penalty_m))
    for start in range(0, len(nodes), COST_ROWS_PER_STEP):  # ~0.5 s for 3,000 stations
        if stop():
            return initial_order
        block = np.rint(1000.0 * cdist(scaled[start:start + COST_ROWS_PER_STEP], scaled))
        block = block.astype(np.int64)
        if end is not None:
            block[:, 0] = np.rint(1000.0 * cdist(scaled[start:start + COST_ROWS_PER_STEP],
                                                 (np.asarray(end, dtype=float) * scale).reshape(1, 3))[:, 0])
        if penalised is not None:
            block += penalty * penalised[start:start + COST_ROWS_PER_STEP]
        cost.extend(block.tolist())
    manager = pywrapcp.RoutingIndexManager(len(nodes), 1, 0)
    routing = pywrapcp.RoutingModel(manager)
    routing.SetArcCostEvaluatorOfAllVehicles(routing.RegisterTransitMatrix(cost))
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.local_search_metaheuristic = (
        routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH)
    params.time_limit.FromMilliseconds(max(1, int(1000 * search_s)))
    routing.AddSearchMonitor(routing.solver().CustomLimit(stop))
    initial = routing.ReadAssignmentFromRoutes([(np.asarray(initial_order) + 1).tolist()], True)
    solution = routing.SolveFromAssignmentWithParameters(initial, params)
    if solution is None:
        return initial_order
    order, index = [], routing.Start(0)
    while not routing.IsEnd(index):
        node = manager.IndexToNode(index)
        if node != 0:
            order.append(node - 1)
        index = solution.Value(routing.NextVar(index))
    return np.asarray(order, dtype=np.int64)
