"""Planner benchmarks: planning wall time per planner on Den Haag blocks, and predicted
reconstructability evaluations per second, from scratch vs incremental.

    from bench_planners import run; results = {}; run(results)   # wired in by run_bench.py
"""

from __future__ import annotations

import time

import numpy as np

from recon_core.data import DEN_HAAG
from recon_core.geometry.camera import CameraModel
from recon_core.geometry.frames import look_at
from recon_core.geometry.meshes import load_scene
from recon_core.geometry.sampling import sample_surface
from recon_core.planning import PlanningContext, PlanRequest, plan_acquisition
from recon_core.planning.constraints import FlightConstraints
from recon_core.planning.evaluation import Pose
from recon_core.planning.pipeline import Progress
from recon_core.planning.tour import TourConfig

CAMERA = CameraModel.from_hfov(800, 600, 70.0)
BLOCKS_M = (100.0, 200.0, 300.0)
SPACING_M = 3.0
"""Sample spacing: ~20 k points on the 300 m block."""
RUNS = (("oblique", "smith"), ("smith2018", "smith"), ("zhou2020", "smith"), ("iterative", "smith"),
        ("iterative", "learned"))
"""(planner, predictor) rows; the last is the issue's 10-minute goal on the 300 m block."""
MAX_IMAGES = {100.0: 150, 200.0: 400, 300.0: 800}
"""The image budget of the optimising planners per block (the oblique grid has its own)."""
TIME_LIMIT_S = 180.0
"""Search time limit of the optimising planners (their ``time_limit_s``): a row whose
seconds reach it stopped there, not by its own rule. The 300 m iterative + learned row gets
the issue's 10 minutes instead."""
GOAL_LIMIT_S = 600.0
TOUR_LIMIT_S = {100.0: 2.0, 200.0: 4.0, 300.0: 6.0}
"""The tour's time limit per block, inside the planner's: the 800 stations of a 300 m plan
toured in 11.0-11.2 km with 6 s, 12.5 km and a climb with 2 s (TourConfig.time_limit_s)."""


def evaluation_rates(context: PlanningContext, predictor: str, views: int = 200,
                     edits: int = 40, pair_updates: bool = True) -> dict:
    """Evaluations/s of one moved view: the incremental evaluator's try_edit vs predicting
    every point again from a full visibility computation. ``pair_updates`` False: Smith's
    affected points are predicted again instead of updated by the moved view's pairs."""
    from recon_core.planning import evaluation

    if not pair_updates:
        default, evaluation.PAIR_UPDATE_MAX_VIEWS = evaluation.PAIR_UPDATE_MAX_VIEWS, 0
        try:
            return evaluation_rates(context, predictor, views, edits)
        finally:
            evaluation.PAIR_UPDATE_MAX_VIEWS = default
    rng = np.random.default_rng(0)
    points = context.samples.positions

    def random_pose():
        target = points[rng.integers(len(points))]
        position = target + rng.uniform([-30, -30, 20], [30, 30, 50])
        return Pose(position, look_at(position, target))

    evaluator = context.evaluator(predictor, CAMERA)
    slots = evaluator.add([random_pose() for _ in range(views)])
    started = time.perf_counter()
    for k in range(edits):
        evaluator.try_edit(remove=(slots[k % len(slots)],), add=(random_pose(),))
    incremental = edits / (time.perf_counter() - started)
    started = time.perf_counter()
    for _ in range(3):
        evaluator.from_scratch()
    scratch = 3 / (time.perf_counter() - started)
    return {"views": views, "points": len(points), "incremental_per_s": incremental,
            "from_scratch_per_s": scratch, "speed_up": incremental / scratch}


def plan_once(context: PlanningContext, planner: str, predictor: str, block: float,
              limit: float = TIME_LIMIT_S) -> dict:
    """One planning run. ``last_reported_iteration`` is the iteration of the final progress
    report, the pipeline's, one after the planner's last (the iterative planner reports its
    grid start as iteration 1); ``stopped_by_limit``: the run reached its time limit."""
    constraints = FlightConstraints(min_altitude=20.0, max_altitude=120.0,
                                    max_images=0 if planner == "oblique" else MAX_IMAGES[block])
    request = PlanRequest(camera=CAMERA, planner=planner, predictor=predictor,
                          constraints=constraints, tour=TourConfig(time_limit_s=TOUR_LIMIT_S[block]),
                          parameters={} if planner == "oblique" else {"time_limit_s": limit})
    progress = Progress()
    started = time.perf_counter()
    result = plan_acquisition(context, request, progress)
    seconds = time.perf_counter() - started
    return {"seconds": seconds, "stage_seconds": result.stage_seconds, "views": len(result.views),
            "last_reported_iteration": progress.last_iteration,
            "stopped_by_limit": planner != "oblique" and seconds >= limit,
            "mean": result.mean_reconstructability, "p10": result.p10_reconstructability,
            "path_length_m": result.path_length_m, "flight_time_s": result.flight_time_s,
            "climb_views": result.climb_views, "tour_time_limit_s": TOUR_LIMIT_S[block],
            "time_limit_s": None if planner == "oblique" else limit}


def run(results: dict, blocks=BLOCKS_M, runs=RUNS, save=lambda results: None) -> dict:
    """Fill ``results["planners"]`` with per-block planning times and evaluation rates;
    ``save(results)`` after each row, so that a run stopped early keeps what it measured."""
    section = results.setdefault("planners", {})
    for block in blocks:
        scene = load_scene(DEN_HAAG, crop_size=block)
        samples = sample_surface(scene.mesh, SPACING_M)
        context = PlanningContext(scene.mesh, samples)
        entry = section[f"{block:.0f}m"] = {
            "points": len(samples),
            "evaluation": {predictor: evaluation_rates(context, predictor)
                           for predictor in ("smith", "learned")}}
        entry["evaluation"]["smith_repredicting"] = evaluation_rates(context, "smith",
                                                                     pair_updates=False)
        save(results)
        for planner, predictor in runs:
            goal = block == 300.0 and (planner, predictor) == ("iterative", "learned")
            row = entry[f"{planner}/{predictor}"] = plan_once(
                context, planner, predictor, block, GOAL_LIMIT_S if goal else TIME_LIMIT_S)
            print(f"{block:.0f} m, {planner}/{predictor}: {row['seconds']:.1f} s, "
                  f"{row['views']} views, mean {row['mean']:.2f}", flush=True)
            save(results)
    return section


def run_goal(results: dict) -> dict:
    """Only the issue's goal row (300 m block, iterative + learned, 10 minutes) into
    ``results["planner_goal"]``: the whole planner section takes over an hour."""
    scene = load_scene(DEN_HAAG, crop_size=300.0)
    samples = sample_surface(scene.mesh, SPACING_M)
    row = plan_once(PlanningContext(scene.mesh, samples), "iterative", "learned", 300.0, GOAL_LIMIT_S)
    results["planner_goal"] = {"block": "300m", "points": len(samples),
                               "max_images": MAX_IMAGES[300.0], **row}
    return results["planner_goal"]


if __name__ == "__main__":
    import json

    print(json.dumps(run({}), indent=1))
