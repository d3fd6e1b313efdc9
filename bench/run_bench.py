"""Benchmarks of the geometry core; writes bench/results.json (quoted in the README).

    make bench            # or: .venv/bin/python bench/run_bench.py
    .venv/bin/python bench/run_bench.py planners    # only the visibility and planner sections
    .venv/bin/python bench/run_bench.py learned     # only the learned predictor and the service
    .venv/bin/python bench/run_bench.py goal        # only the 300 m iterative + learned planning
    .venv/bin/python bench/run_bench.py core        # only Smith, oblique planning, upload, simulation

Scene: the bundled Den Haag model cropped to a 300 m block. Views: a nadir + 4-oblique grid.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import bench_learned
import bench_planners
import bench_service
import numpy as np
from common import best_of, grid_views

from recon_core.data import DEN_HAAG
from recon_core.flight.mavlink_client import MissionClient, free_udp_port
from recon_core.flight.mission import viewpoints_to_waypoints, waypoints_to_raw_items
from recon_core.flight.vehicle_sim import SimulatedVehicle
from recon_core.geometry.camera import CameraModel
from recon_core.geometry.meshes import load_scene
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.visibility import RayCaster, VisibilityConfig, candidate_pairs, compute_visibility
from recon_core.machine import cpu_model
from recon_core.planning import PlanningContext, PlanRequest, plan_acquisition
from recon_core.planning.oblique import ObliqueGridConfig
from recon_core.prediction.heuristics import smith_reconstructability

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results.json"


@dataclass(frozen=True)
class BlockCase:
    """The case every section of main() runs on, and so each section rerun alone: the bundled
    Den Haag model cropped to a 300 m block, an 800 x 600 camera, a 120 m visibility range."""

    scene: object
    camera: CameraModel
    caster: RayCaster
    config: VisibilityConfig

    @property
    def description(self) -> str:
        return f"Den Haag, 300 m block, {len(self.scene.mesh.faces)} faces"


def block_case() -> BlockCase:
    scene = load_scene(DEN_HAAG, crop_size=300.0)
    return BlockCase(scene, CameraModel.from_hfov(800, 600, 70.0), RayCaster(scene.mesh),
                     VisibilityConfig(max_range=120.0))


def read_results() -> dict:
    """results.json as it is, so that a section rerun alone keeps the others."""
    return json.loads(RESULTS.read_text()) if RESULTS.exists() else {}


def write_results(results: dict) -> None:
    RESULTS.write_text(json.dumps(results, indent=2))


def machine() -> dict:
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform(),
            "load_average_at_start": os.getloadavg()}


def bench_simulation() -> dict:
    """Images/hour of the renderer at 800 x 600, and stage times of a full flight (render,
    SIFT, matching, triangulation, bundle adjustment, dense stereo, evaluation, labels)."""
    import dataclasses
    import tempfile

    from recon_core.sim import dataset
    from recon_core.sim.render import Renderer
    from recon_core.sim.scenes import generate_scene
    from recon_core.sim.trajectories import TrajectorySpec, make_trajectory

    camera = CameraModel.from_hfov(800, 600, 70.0)
    scene = generate_scene("residential", 0, 120.0)
    views = make_trajectory(scene, camera, TrajectorySpec("bench", "oblique", altitude=50.0,
                                                          front_overlap=0.6, side_overlap=0.6,
                                                          margin_m=10.0))
    views = views.subset(np.linspace(0, len(views) - 1, 30).astype(int))
    renderer = Renderer(scene)
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for position, rotation in zip(views.positions, views.rotations, strict=True):
        renderer.render(position, rotation, camera, rng)
    render_s = (time.perf_counter() - started) / len(views)

    config = dataclasses.replace(
        dataset.PRESETS["tiny"](), scenes=[dataset.SceneSpec("residential_bench", "residential", 0, 80.0)],
        trajectories=[TrajectorySpec("oblique", "oblique", altitude=45.0, front_overlap=0.7,
                                     side_overlap=0.6, margin_m=5.0)],
        proxy_levels=("fine", "box"), image_width=640, image_height=480, sample_spacing=1.0)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        manifest = dataset.generate(config, Path(tmp))
        total_s = time.perf_counter() - started
        timings = json.loads((Path(tmp) / "flights/residential_bench/oblique/timings.json").read_text())
    images = int(timings["images"])
    labelled = sum(entry["labelled_points"] for entry in manifest["samples"])
    return {
        "render_800x600_s_per_image": render_s, "render_images_per_hour": 3600.0 / render_s,
        "flight": {"scene": "residential, 80 m", "images": images, "resolution": "640x480",
                   "total_s": total_s, "stage_s": timings,
                   "images_per_hour_end_to_end": 3600.0 * images / total_s,
                   "labelled_points": labelled,
                   "labelled_points_per_hour": 3600.0 * labelled / total_s},
        "note": "one process; stage_s from the flight's timings.json (reconstruct_* are its parts)",
    }


def bench_visibility(case: BlockCase) -> dict:
    """Our batched visibility pipeline vs raw embreex on exactly the same occlusion rays."""
    camera, caster, config = case.camera, case.caster, case.config
    samples = sample_surface(case.scene.mesh, 2.0, seed=0)
    views = grid_views(30.0, 60.0, 150.0, camera)
    visibility = compute_visibility(samples.positions, samples.normals, views, caster, config)
    ours = best_of(lambda: compute_visibility(samples.positions, samples.normals, views, caster,
                                              config))
    _, _, origins, directions, lengths = candidate_pairs(
        samples.positions, samples.normals, views, slice(0, len(views)), config)
    origins32 = (origins - caster.shift).astype(np.float32)
    directions32 = directions.astype(np.float32)
    raw = best_of(lambda: caster.scene.run(origins32, directions32,
                                           dists=lengths.astype(np.float32), query="OCCLUDED"))
    occlusion_only = best_of(lambda: caster.occluded(origins, directions, lengths))
    return {
        "points": len(samples), "views": len(views), "rays": int(visibility.rays_cast),
        "visible_pairs": int(len(visibility.view_index)),
        "pipeline_s": ours, "pipeline_rays_per_s": visibility.rays_cast / ours,
        "occlusion_wrapper_rays_per_s": len(lengths) / occlusion_only,
        "raw_embreex_s": raw, "raw_embreex_rays_per_s": len(lengths) / raw,
        "note": "pipeline = point grid, cell culling, frustum/range/facing tests + occlusion rays "
                "+ CSR assembly; raw = embreex EmbreeScene.run(OCCLUDED) on the same pre-converted rays",
    }


def core_sections(results: dict, case: BlockCase) -> None:
    """Sections 2-5 of main(): the Smith heuristic, oblique planning, the MAVLink upload and
    the simulation lab, on the block and its sample points."""
    scene, camera, caster, config = case.scene, case.camera, case.caster, case.config
    samples = sample_surface(scene.mesh, 2.0, seed=0)
    # 2. Smith heuristic at 20k points x 200 views.
    rng = np.random.default_rng(0)
    pick = rng.choice(len(samples), 20_000, replace=False)
    views200 = grid_views(30.0, 60.0, 90.0, camera)
    views200 = views200.subset(rng.choice(len(views200), 200, replace=False))
    points, normals = samples.positions[pick], samples.normals[pick]
    vis200 = compute_visibility(points, normals, views200, caster, config)
    smith_s = best_of(
        lambda: smith_reconstructability(points, normals, views200.positions, vis200))
    counts = vis200.counts()
    pairs = int(np.sum(counts * (counts - 1) // 2))
    results["smith"] = {"points": 20_000, "views": 200,
                        "mean_views_per_point": float(counts.mean()),
                        "view_pairs": pairs, "seconds": smith_s,
                        "points_per_s": 20_000 / smith_s, "pairs_per_s": pairs / smith_s}

    # 3. Oblique-grid planning of the same block (grid, safety checks, tour), in-process.
    request = PlanRequest(camera=camera, grid=ObliqueGridConfig(flight_altitude=60.0,
                                                                front_overlap=0.8, side_overlap=0.7))
    context = PlanningContext(scene.mesh)
    plan = plan_acquisition(context, request)
    plan_s = best_of(lambda: plan_acquisition(context, request), repeats=2)
    results["oblique_planning"] = {
        "views": len(plan.views), "path_length_m": plan.path_length_m, "seconds": plan_s,
        "tour_time_limit_s": request.tour.time_limit_s,
        "note": "80 % front / 70 % side overlap at 60 m; includes the tour solver's time budget"}

    # 4. MAVLink mission upload of that plan to the simulated vehicle over UDP loopback.
    waypoints = viewpoints_to_waypoints(plan.views, scene.origin)
    items = waypoints_to_raw_items(waypoints)
    port = free_udp_port()
    with SimulatedVehicle(port, home=scene.origin) as _, \
            MissionClient(f"udpin://127.0.0.1:{port}") as client:
        client.connect()
        upload_s = best_of(lambda: client.upload(items))
    results["mission_upload"] = {"items": len(items), "seconds": upload_s,
                                 "items_per_s": len(items) / upload_s,
                                 "note": "MAVSDK mission_raw upload, ground station to the "
                                         "simulated vehicle (MAVSDK server plugins), loopback"}

    # 5. Simulation lab: rendering alone, then one flight through the whole chain.
    results["simulation"] = bench_simulation()


def main() -> None:
    case = block_case()
    results = {"machine": machine(), "scene": case.description}

    # 1. Visibility: our batched pipeline vs raw embreex on exactly the same occlusion rays.
    results["visibility"] = bench_visibility(case)
    core_sections(results, case)

    # 6. Learned predictor throughput (fp32, bf16) beside matmul and smith, same run.
    bench_learned.run(results)

    # 7. The prediction service's round trip against the same prediction in-process.
    bench_service.run(results)

    # 8. Planners: wall time per block size, incremental vs from-scratch evaluations.
    bench_planners.run(results)

    write_results(results)
    print(json.dumps(results, indent=2))
    print(f"wrote {RESULTS}")


def visibility_section(results: dict) -> None:
    """results["visibility"] and the machine it ran on, for the sections that rerun it alone."""
    results["visibility_machine"] = machine()
    results["visibility"] = bench_visibility(block_case())


def only_planners() -> None:
    """``run_bench.py planners``: rerun the visibility and planner sections alone and update
    them in results.json, keeping the other sections."""
    results = read_results() or {"machine": machine()}
    results.pop("planners", None)
    results["planners_machine"] = machine()
    visibility_section(results)
    write_results(results)
    bench_planners.run(results, save=write_results)
    print(f"wrote the visibility and planners sections of {RESULTS}")


def only_learned() -> None:
    """``run_bench.py learned``: rerun the learned predictor and service sections alone and
    update them in results.json, keeping the other sections."""
    results = read_results()
    results["learned_machine"] = machine()
    bench_learned.run(results)
    bench_service.run(results)
    write_results(results)
    print(json.dumps({k: results[k] for k in ("learned_predictor", "prediction_service")}, indent=2))
    print(f"wrote the learned predictor and service sections of {RESULTS}")


def only_core() -> None:
    """``run_bench.py core``: rerun the Smith, oblique-planning, upload and simulation sections
    alone and update them in results.json (with the machine they ran on), keeping the others."""
    results = read_results()
    results["machine"] = machine()
    case = block_case()
    results["scene"] = case.description
    core_sections(results, case)
    write_results(results)
    print(json.dumps({k: results[k] for k in ("smith", "oblique_planning", "mission_upload", "simulation")},
                     indent=2))
    print(f"wrote the smith, oblique_planning, mission_upload and simulation sections of {RESULTS}")


def only_visibility() -> None:
    """``run_bench.py visibility``: rerun the visibility section alone (seconds) and update it
    in results.json, keeping the others."""
    results = read_results()
    visibility_section(results)
    write_results(results)
    print(json.dumps(results["visibility"], indent=2))
    print(f"wrote the visibility section of {RESULTS}")


def only_goal() -> None:
    """``run_bench.py goal``: plan the 300 m block with iterative + learned alone (the issue's
    10-minute goal) and update that section of results.json, keeping the others."""
    results = read_results()
    results["planner_goal_machine"] = machine()
    print(json.dumps(bench_planners.run_goal(results), indent=2))
    write_results(results)
    print(f"wrote the planner_goal section of {RESULTS}")


if __name__ == "__main__":
    import sys

    sections = {"planners": only_planners, "learned": only_learned, "goal": only_goal,
                "visibility": only_visibility, "core": only_core}
    if sys.argv[1:] and sys.argv[1] not in sections:
        sys.exit(f"usage: run_bench.py [{' | '.join(sections)}]")
    sections[sys.argv[1]]() if sys.argv[1:] else main()
