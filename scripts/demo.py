"""`make demo`: the onsite loop on a Den Haag block, every node in its own process.

1. A simulated pre-flight (rendered in the simulation lab) is written as a rosbag2 bag and
   played by `recon bag play` into proxy_builder (source: stream), which reconstructs the
   proxy from the images and their GNSS-noisy poses.
2. view_planner plans on that proxy: the paper's iterative planner guided by the learned
   predictor (with the pre-flight images), and, as the industry baseline, the densest oblique
   grid within the same image budget.
3. mission_bridge uploads the iterative plan to the simulated MAVLink vehicle (MAVSDK server
   plugins: a simulator, not an autopilot) and flies it. Every --replan-every photos the
   vehicle holds and view_planner re-plans the rest: the photos taken, rendered at the
   vehicle's true poses by sim_camera (a simulation fake of the camera driver) and streamed
   back, join the pre-flight images of the learned predictor.
4. Both plans (the iterative one as flown) are rendered at their poses, reconstructed by the
   simulation lab's chain (pycolmap, SGBM) from GNSS-noisy poses, aligned to the true scene
   and scored, like `recon eval planner`.

out/demo/ gets report.html (one page for a browser), summary.md and summary.json, the
pre-flight bag, the mission exports, the photo and capture logs, a flight log, the lab's runs
and the nodes' logs.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
import yaml

REPO = Path(__file__).resolve().parents[1]
OVERLAPS = (0.8, 0.75, 0.7, 0.65, 0.6, 0.55, 0.5)
"""Overlaps the baseline grid tries at each altitude, densest first."""
BASELINE_CLIMB_M = 10.0
"""The baseline grid tries each altitude from the flight altitude up, in this step, until one
of OVERLAPS fits the image budget. Its stations cover the proxy's footprint only (margin 0):
with the usual margin, which lets the obliques reach the proxy's edge, no five-camera grid of
this block fits a small budget."""


def write_params(path: Path, nodes: list[str], out: Path, args: argparse.Namespace, port: int,
                 domain_id: int, home, scene) -> Path:
    """The shipped config/graph.yaml with this run's nodes, stream proxy, planner, port and
    paths."""
    params = yaml.safe_load((REPO / "config" / "graph.yaml").read_text())
    params["/recon_graph"]["ros__parameters"].update(domain_id=domain_id, log_dir=str(out / "logs"),
                                                     nodes=nodes)
    params["/proxy_builder"]["ros__parameters"] = {
        "source": "stream", "stream_reliability": "reliable", "work_dir": str(out / "stream"),
        "ground_z": float(scene.ground_z), "sample_spacing": args.sample_spacing,
        "area_of_interest": [float(v) for v in scene.extent],  # the block to map
        "origin_latitude": float(scene.origin[0]), "origin_longitude": float(scene.origin[1]),
        "origin_altitude": float(scene.origin[2])}
    preflight = str(out / "stream" / "preflight")
    params["/view_planner"]["ros__parameters"].update(
        flight_altitude=args.altitude, sample_spacing=args.sample_spacing,
        preflight_dir=preflight,
        # sim_camera renders each photo on the same cores as everything else, so on a loaded
        # 2-core machine its images trailed the photo count by more than the default 10 s
        # (14 of 16 arrived in a CI run): the held vehicle waits for them instead.
        inflight_wait_s=30.0,
        planner_parameters=yaml.safe_dump({"iterative": {"time_limit_s": args.planning_time}}))
    params["/recon_predictor"]["ros__parameters"].update(preflight_dir=preflight)
    params["/mission_bridge"]["ros__parameters"].update(
        mavlink_endpoint=f"udpin://127.0.0.1:{port}", export_dir=str(out / "mission"),
        speed=args.speed, home=[float(v) for v in home], replan_time_limit_s=args.replan_time)
    params["/sim_camera"] = {"ros__parameters": {
        "capture_log": str(out / "capture_log.jsonl"), "scene_path": str(args.scene),
        "crop_size": float(args.crop_size)}}
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


class Stages:
    """Wall time of each step, for the report."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._started = time.perf_counter()

    def done(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = now - self._started
        self._started = now
        print(f"[demo] {name}: {self.seconds[name]:.0f} s", flush=True)


def run(args: argparse.Namespace) -> dict:
    import rclpy
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from recon_core.flight.mavlink_client import free_udp_port
    from recon_core.geometry.frames import enu_to_geodetic
    from recon_core.graph_launcher import NodeGraph, read_graph_config
    from recon_core.msgconv import mesh_from_msg, viewpoints_from_msg
    from recon_core.planning.constraints import SafetyChecker, safe_takeoff_point
    from recon_core.planning.oblique import ObliqueGridConfig, plan_oblique_grid
    from recon_core.sim.dataset import build_scene, load_sim_scene
    from recon_core.sim.planner_eval import PlannerEvalConfig, scene_spec
    from recon_core.sim.preflight_bag import write_preflight_bag
    from recon_interfaces.action import ExecuteMission, PlanAcquisition
    from recon_interfaces.msg import ProxyMesh

    out = args.out.resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    stages = Stages()
    spec = scene_spec(str(args.scene), crop_size=args.crop_size)
    lab = PlannerEvalConfig(scene=spec, altitude=args.altitude)
    sim = dataclasses.replace(lab.sim, scenes=[spec], proxy_levels=())
    scene = load_sim_scene(spec)
    build_scene(out / "lab", spec, sim)  # the true scene's surface samples, for the scores
    bag = out / "preflight_bag"
    preflight = write_preflight_bag(bag, spec, sim)
    stages.done(f"pre-flight rendered into a bag ({preflight['images']} images)")

    port = free_udp_port()
    domain_id = args.domain_id if args.domain_id is not None else random.randint(100, 199)
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    print(f"[demo] scene {spec.name}, {args.crop_size:.0f} m block; ROS_DOMAIN_ID={domain_id}",
          flush=True)
    # The planning nodes first; the bridge and the vehicle once the proxy shows where to take off.
    planning_graph = NodeGraph(read_graph_config(write_params(
        out / "graph_params.yaml", ["proxy_builder", "recon_predictor", "view_planner"], out, args,
        port, domain_id, np.zeros(3), scene)), echo=False)
    planning_graph.start()
    flight_graph, vehicle = None, None
    rclpy.init()
    node = rclpy.create_node("demo_client")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    summary: dict = {"scene": str(args.scene), "crop_size_m": args.crop_size,
                     "origin": list(scene.origin), "budget_images": args.max_images,
                     "outputs": str(out), "preflight_images": preflight["images"]}
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        progress, meshes = [], []
        node.create_subscription(String, "/proxy_builder/progress",
                                 lambda m: progress.append(json.loads(m.data)), latched)
        node.create_subscription(ProxyMesh, "/proxy/mesh", meshes.append, latched)
        build = node.create_client(Trigger, "/proxy_builder/build")
        planner = ActionClient(node, PlanAcquisition, "/view_planner/plan")
        mission_client = ActionClient(node, ExecuteMission, "/mission_bridge/execute")
        _until(executor, lambda: build.service_is_ready() and planner.server_is_ready(), 90.0,
               f"the graph to come up; see {out / 'logs'}")

        played = subprocess.run([sys.executable, "-m", "recon_core.cli", "bag", "play", str(bag),
                                 "--rate", "4", "--wait-for-subscribers", "30"],
                                capture_output=True, text=True, timeout=300)
        if played.returncode != 0:
            raise RuntimeError(f"bag play failed: {played.stderr}")
        _until(executor, lambda: bool(progress) and progress[-1]["received"] >= preflight["images"],
               120.0, "proxy_builder to receive the pre-flight")
        answer = build.call_async(Trigger.Request())
        _until(executor, answer.done, 600.0, "the proxy build")
        if not answer.result().success:
            raise RuntimeError(f"proxy build failed: {answer.result().message}")
        _until(executor, lambda: bool(meshes), 30.0, "/proxy/mesh")
        proxy = mesh_from_msg(meshes[-1])
        proxy.export(out / "proxy.ply")
        summary["proxy"] = {"message": answer.result().message, "faces": len(proxy.faces),
                            **_proxy_error(proxy, scene)}
        stages.done(f"proxy from the stream ({answer.result().message})")

        # Take off from the open ground nearest the map origin (which may lie inside a
        # building) whose climb keeps the clearance from the proxy, which the bridge checks,
        # and from the true scene, which a drone would hit.
        home = safe_takeoff_point(SafetyChecker(trimesh.util.concatenate([proxy, scene.mesh])),
                                  8.0, args.altitude)
        if home is None:
            raise RuntimeError("no open ground within 200 m of the origin to take off from")
        summary["home_map_m"] = [float(v) for v in home]
        lat, lon, alt = (float(v) for v in enu_to_geodetic(home, scene.origin))
        vehicle = subprocess.Popen(
            [sys.executable, "-m", "recon_core.flight.vehicle_sim", "--port", str(port),
             "--home", f"{lat},{lon},{alt}", "--speed", str(args.speed),
             "--speedup", str(args.speedup), "--photo-log", str(out / "photo_log.json"),
             "--capture-log", str(out / "capture_log.jsonl")],
            stdout=open(out / "vehicle.log", "w"), stderr=subprocess.STDOUT)
        flight_graph = NodeGraph(read_graph_config(write_params(
            out / "graph_params_flight.yaml", ["mission_bridge", "sim_camera"], out, args, port,
            domain_id, home,
            scene)), echo=False)
        flight_graph.start()
        print(f"[demo] vehicle on udp {port}, taking off at ({home[0]:.0f}, {home[1]:.0f}) m", flush=True)

        plans = {}
        goal = _plan_goal(PlanAcquisition, "iterative", args.predictor, home, args.max_images,
                          sim.camera)
        plans["iterative"] = _call_action(
            executor, planner, goal, args.planning_time + 300.0,
            lambda f: print(f"[demo] planning: iteration {f.iteration}, {f.num_views} views, "
                            f"mean {f.mean_reconstructability:.2f}", flush=True))
        if plans["iterative"].error_code != 0:
            raise RuntimeError(f"planning failed ({plans['iterative'].error_code}): "
                               f"{plans['iterative'].message}")
        stages.done(f"iterative plan ({len(viewpoints_from_msg(plans['iterative'].viewpoints))} views)")
        altitudes = np.arange(args.altitude, args.max_altitude + 1e-6, BASELINE_CLIMB_M)
        for altitude, overlap in ((a, o) for a in altitudes for o in OVERLAPS):
            grid = ObliqueGridConfig(float(altitude), overlap, overlap, margin=0.0)
            if len(plan_oblique_grid(proxy, sim.camera, grid)) > 1.2 * args.max_images:
                continue  # too many even if the safety check drops some: do not ask
            goal = _plan_goal(PlanAcquisition, "oblique", args.predictor, home, args.max_images,
                              sim.camera)
            goal.parameters_yaml = json.dumps({"front_overlap": overlap, "side_overlap": overlap,
                                               "flight_altitude": float(altitude), "margin": 0.0})
            answer = _call_action(executor, planner, goal, 300.0, lambda f: None)
            if answer.error_code == 0:
                plans["oblique"] = answer
                summary["baseline"] = {"overlap": overlap, "altitude_m": float(altitude)}
                break
        if "oblique" not in plans:
            raise RuntimeError(f"no oblique grid fits {args.max_images} images: {answer.message}")
        stages.done(f"oblique baseline ({len(viewpoints_from_msg(plans['oblique'].viewpoints))} "
                    f"views at {overlap:.0%} overlap, {altitude:.0f} m)")

        track, replans = [], []
        last_print = [0.0]

        def on_feedback(f):
            track.append((time.monotonic(), f.current_item, f.position.x, f.position.y,
                          f.position.z))
            if f.last_replan and (not replans or replans[-1]["note"] != f.last_replan):
                replans.append({"after_photos": int(f.current_item), "note": f.last_replan})
                print(f"[demo] re-plan after {f.current_item} photos: {f.last_replan}", flush=True)
            if time.monotonic() - last_print[0] > 2.0:
                last_print[0] = time.monotonic()
                print(f"[demo] flying: photo {f.current_item}/{f.total_items} at "
                      f"({f.position.x:.0f}, {f.position.y:.0f}, {f.position.z:.0f}) m", flush=True)

        _until(executor, mission_client.server_is_ready, 90.0, f"mission_bridge; see {out / 'logs'}")
        mission = _call_action(executor, mission_client,
                               ExecuteMission.Goal(viewpoints=plans["iterative"].viewpoints, start=True,
                                                   replan_every=args.replan_every),
                               args.timeout_s, on_feedback)
        if mission.error_code != 0:
            raise RuntimeError(f"mission failed ({mission.error_code}): {mission.message}")
        flown = viewpoints_from_msg(mission.flown_viewpoints)
        summary["mission"] = {"photos_taken": mission.photos_taken, "message": mission.message,
                              "wall_time_s": mission.flight_time_s, "speedup": args.speedup,
                              "replan_every": args.replan_every, "replans": mission.replans,
                              "replans_kept_old": mission.replans_kept_old,
                              "replan_hold_s": mission.replan_hold_s, "replan_notes": replans}
        _write_track(out / "flight_log.csv", track)
        stages.done(f"flight ({mission.photos_taken} photos, simulated at {args.speedup:g}x)")
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        for graph in (flight_graph, planning_graph):
            if graph is not None:
                graph.stop()
        if vehicle is not None:
            vehicle.send_signal(signal.SIGINT)
            try:
                vehicle.wait(15)
            except subprocess.TimeoutExpired:
                vehicle.kill()

    photos = _photo_errors(out / "photo_log.json", flown, scene.origin)
    summary["photos"] = photos
    summary["runs"] = {}
    for name, plan in plans.items():
        views = flown if name == "iterative" else viewpoints_from_msg(plan.viewpoints)
        summary["runs"][name] = _score(out, name, plan, views, scene, sim, lab.threshold, proxy, args)
        stages.done(f"{name}: rendered, reconstructed and scored")
    summary["threshold_m"] = lab.threshold
    summary["stages_s"] = stages.seconds
    summary["total_s"] = float(sum(stages.seconds.values()))
    figures = _figures(out, scene, proxy, plans, track, summary, lab.threshold, flown)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _write_markdown(out / "summary.md", summary)
    _write_report(out / "report.html", summary, figures)
    return summary


def _until(executor, condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        executor.spin_once(timeout_sec=0.1)


def _plan_goal(action, planner: str, predictor: str, home, max_images: int, camera):
    """A PlanAcquisition goal with the lab's camera, so that the plan is rendered as planned."""
    from recon_core.msgconv import fill_camera

    goal = action.Goal(planner=planner, predictor=predictor, max_images=max_images)
    goal.home.x, goal.home.y, goal.home.z = (float(v) for v in home)
    fill_camera(goal.camera, camera)
    return goal


def _call_action(executor, client, goal, timeout_s: float, on_feedback):
    sent = client.send_goal_async(goal, feedback_callback=lambda m: on_feedback(m.feedback))
    _until(executor, sent.done, 30.0, f"{client._action_name} to accept the goal")
    handle = sent.result()
    if handle is None or not handle.accepted:
        raise RuntimeError(f"goal rejected by {client._action_name}")
    result = handle.get_result_async()
    _until(executor, result.done, timeout_s, f"{client._action_name} to finish")
    return result.result().result


def _proxy_error(proxy, scene) -> dict:
    """How far the streamed proxy's roofs lie from the true ones (the true roofs' distance to
    the proxy), in metres."""
    import trimesh

    roofs = (scene.mesh.face_normals[:, 2] > 0.5) & (scene.mesh.triangles_center[:, 2] > scene.ground_z + 3.0)
    _, distance, _ = trimesh.proximity.closest_point(proxy, scene.mesh.triangles_center[roofs])
    return {"roof_distance_median_m": float(np.median(distance)),
            "roof_distance_p90_m": float(np.percentile(distance, 90))}


def _write_track(path: Path, track) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["t_s", "photos_done", "x_m", "y_m", "z_m"])
        t0 = track[0][0] if track else 0.0
        writer.writerows([(round(t - t0, 3), i, round(x, 2), round(y, 2), round(z, 2))
                          for t, i, x, y, z in track])


def _photo_errors(path: Path, views, origin) -> dict:
    """Where the vehicle took each photo, against the plan."""
    from recon_core.geometry.frames import geodetic_to_enu

    photos = json.loads(path.read_text())
    lla = np.array([[p["latitude_deg"], p["longitude_deg"], p["absolute_altitude_m"]]
                    for p in photos]).reshape(-1, 3)
    taken = geodetic_to_enu(lla, origin).reshape(-1, 3)
    errors = (np.linalg.norm(taken - views.positions, axis=1) if len(taken) == len(views)
              else np.array([np.inf]))
    return {"logged": len(photos), "planned": len(views), "max_position_error_m": float(errors.max()),
            "mean_position_error_m": float(errors.mean())}


def _score(out: Path, name: str, plan, views, scene, sim, threshold: float, proxy, args) -> dict:
    """Fly ``views`` (the plan, or what was flown of it) in the simulation lab (render at its
    poses, reconstruct from noisy ones), score it against the true scene, and predict it on
    the proxy for the maps."""
    from recon_core.geometry.camera import ViewSet
    from recon_core.geometry.views_io import save_views
    from recon_core.sim.dataset import recorded_poses
    from recon_core.sim.planner_eval import score_flight

    views = ViewSet(views.positions, views.rotations, sim.camera)
    directory = out / "lab" / "runs" / name
    directory.mkdir(parents=True, exist_ok=True)
    save_views(directory / "views.json", views, kind="true", planner=name)
    save_views(directory / "recorded.json", recorded_poses(views, scene.name, name, sim),
               kind="recorded", pose_noise=sim.pose_noise)
    with np.load(out / "lab" / "scenes" / scene.name / "truth_samples.npz") as data:
        truth_samples = data["positions"]
    score = score_flight(directory, scene, truth_samples, sim, threshold)
    values, samples = _predicted(proxy, views, args)
    np.savez_compressed(directory / "predicted.npz", points=samples, values=values)
    return {**score, "path_length_m": plan.path_length_m, "flight_time_s": plan.flight_time_s,
            "planning_time_s": plan.planning_time_s,
            "predicted_mean": plan.mean_reconstructability, "predicted_p10": plan.p10_reconstructability}


def _predicted(proxy, views, args) -> tuple[np.ndarray, np.ndarray]:
    """The spatial learned predictor's value at each proxy sample point for ``views``."""
    from recon_core.geometry.sampling import sample_surface
    from recon_core.planning import PlanningContext
    from recon_core.planning.evaluation import Pose

    samples = sample_surface(proxy, args.sample_spacing, seed=0)
    evaluator = PlanningContext(proxy, samples).evaluator("learned", views.camera)
    evaluator.add([Pose(p, r) for p, r in zip(views.positions, views.rotations)])
    return evaluator.values, samples.positions


def _figures(out: Path, scene, proxy, plans, track, summary, threshold: float, flown) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from recon_core.msgconv import viewpoints_from_msg

    figures = {}
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.2), dpi=100)
    for axis, name in zip(axes, ("iterative", "oblique")):
        up = proxy.face_normals[:, 2] > 0.2
        axis.add_collection(PolyCollection(proxy.triangles[up][:, :, :2], array=proxy.triangles_center[up, 2],
                                           cmap="Greys", edgecolors="none", alpha=0.8))
        path = np.array([[p.pose.position.x, p.pose.position.y] for p in plans[name].path.poses])
        views = viewpoints_from_msg(plans[name].viewpoints)
        axis.plot(path[:, 0], path[:, 1], "-", color="tab:orange", lw=0.7, label="planned path")
        if name == "iterative" and track:
            flown_track = np.array([(x, y) for _, _, x, y, _ in track])
            axis.plot(flown_track[:, 0], flown_track[:, 1], ".", color="tab:blue", ms=1.2,
                      label="flown (telemetry)")
            axis.scatter(flown.positions[:, 0], flown.positions[:, 1], marker="x", s=22,
                         color="tab:red", linewidths=0.8, label="photos taken (after re-plans)")
        scatter = axis.scatter(views.positions[:, 0], views.positions[:, 1], c=views.positions[:, 2],
                               s=14, cmap="viridis", edgecolors="k", linewidths=0.3)
        axis.set_title(f"{name}: {len(views)} views", fontsize=10)
        axis.set_aspect("equal")
        axis.autoscale_view()
        axis.set_xlabel("East (m)")
        axis.set_ylabel("North (m)")
        axis.legend(loc="upper right", fontsize=7)
    fig.colorbar(scatter, ax=axes.tolist(), shrink=0.8, label="view altitude (m)")
    figures["plans"] = out / "plans.png"
    fig.savefig(figures["plans"])
    plt.close(fig)

    fig, axes = plt.subplots(2, 2, figsize=(12, 11), dpi=100)
    truth = np.load(out / "lab" / "scenes" / scene.name / "truth_samples.npz")["positions"]
    order = np.argsort(truth[:, 2])
    for column, name in enumerate(("iterative", "oblique")):
        run = summary["runs"][name]
        with np.load(out / "lab" / "runs" / name / "predicted.npz") as data:
            points, values = data["points"], data["values"]
        up = np.argsort(points[:, 2])
        image = axes[0, column].scatter(points[up, 0], points[up, 1], c=values[up], s=2, cmap="viridis",
                                        vmin=0, vmax=1, rasterized=True)
        axes[0, column].set_title(f"{name}: predicted reconstructability on the proxy "
                                  f"(mean {values.mean():.2f})", fontsize=9)
        fig.colorbar(image, ax=axes[0, column], shrink=0.8)
        with np.load(out / "lab" / "runs" / name / "truth.npz") as data:
            completeness = np.minimum(data["completeness"], 2 * threshold)
        image = axes[1, column].scatter(truth[order, 0], truth[order, 1], c=completeness[order], s=0.4,
                                        cmap="RdYlGn_r", vmin=0, vmax=2 * threshold, rasterized=True)
        axes[1, column].set_title(f"{name}: distance of the true surface to the reconstruction, "
                                  f"F {run['f_score']:.2f}", fontsize=9)
        fig.colorbar(image, ax=axes[1, column], shrink=0.8, label="m")
    for axis in axes.ravel():
        axis.set_aspect("equal")
        axis.set_xticks([])
        axis.set_yticks([])
    figures["maps"] = out / "maps.png"
    fig.savefig(figures["maps"])
    plt.close(fig)
    return figures


def _metric_rows(summary: dict) -> list[tuple[str, ...]]:
    def cm(value):
        return "-" if value is None else f"{100 * value:.1f}"

    rows = [("", "iterative (flown)", "oblique grid")]
    runs = [summary["runs"]["iterative"], summary["runs"]["oblique"]]
    for label, key in (("images", lambda r: f"{r['images']}"),
                       ("registered by SfM", lambda r: f"{r['registered_images']}"),
                       ("path length", lambda r: f"{r['path_length_m']:.0f} m"),
                       ("estimated flight time", lambda r: f"{r['flight_time_s'] / 60:.1f} min"),
                       ("planning time", lambda r: f"{r['planning_time_s']:.0f} s"),
                       ("predicted reconstructability, mean / p10",
                        lambda r: f"{r['predicted_mean']:.2f} / {r['predicted_p10']:.2f}"),
                       ("precision", lambda r: f"{r['precision']:.3f}"),
                       ("recall", lambda r: f"{r['recall']:.3f}"),
                       ("F-score", lambda r: f"{r['f_score']:.3f}"),
                       ("accuracy 90 % (cm)", lambda r: cm(r["accuracy_m"]["90"])),
                       ("completeness 80 % (cm)", lambda r: cm(r["completeness_m"]["80"]))):
        rows.append((label, *(key(run) for run in runs)))
    return rows


def _run_rows(summary: dict) -> list[tuple[str, str]]:
    photos, proxy = summary["photos"], summary["proxy"]
    rows = [("step", "wall time")] + [(name, f"{seconds:.0f} s")
                                      for name, seconds in summary["stages_s"].items()]
    mission = summary["mission"]
    rows += [("total", f"{summary['total_s'] / 60:.1f} min"),
             (f"re-plans in flight (every {mission['replan_every']} photos): replaced / kept the old",
              f"{mission['replans']} / {mission['replans_kept_old']}, vehicle held "
              f"{mission['replan_hold_s']:.0f} s in all"),
             ("streamed proxy: true roofs' distance to it, median / p90",
              f"{proxy['roof_distance_median_m']:.2f} / {proxy['roof_distance_p90_m']:.2f} m"),
             ("photos taken by the simulated vehicle", f"{photos['logged']} of {photos['planned']}"),
             ("photo position error, mean / max",
              f"{photos['mean_position_error_m']:.2f} / {photos['max_position_error_m']:.2f} m")]
    return rows


def _write_markdown(path: Path, summary: dict) -> None:
    def table(rows):
        header, *body = rows
        return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                         + ["| " + " | ".join(row) + " |" for row in body])

    path.write_text(f"""# Demo run

Scene `{summary['scene']}`, {summary['crop_size_m']:.0f} m block, origin {summary['origin']};
image budget {summary['budget_images']}; scores at {summary['threshold_m']:.3f} m.

{table(_metric_rows(summary))}

{table(_run_rows(summary))}

Files: `report.html`, `plans.png`, `maps.png`, `preflight_bag/`, `mission/` (plan.json,
mission.plan, path.kml, colmap/, viewpoints.csv), `photo_log.json`, `flight_log.csv`,
`lab/runs/`, `logs/`.
""")


def _write_report(path: Path, summary: dict, figures: dict) -> None:
    """report.html: the run in one page a person opens in a browser."""
    from recon_core.html_report import Section, write_html_report

    baseline = summary["baseline"]
    write_html_report(path, "Demo run: the onsite loop on a Den Haag block", [
        Section("The run", [
            f"Scene {summary['scene']}, a {summary['crop_size_m']:.0f} m block; map origin "
            f"{summary['origin']}. A {summary['preflight_images']}-image pre-flight, rendered in "
            "the simulation lab, was played from a rosbag2 bag into proxy_builder, which "
            "reconstructed the proxy. view_planner planned on it with the iterative planner and "
            f"the learned predictor, and an oblique grid ({baseline['overlap']:.0%} overlap at "
            f"{baseline['altitude_m']:.0f} m, stations over the proxy's footprint: the lowest and "
            f"densest within the same {summary['budget_images']}-image budget) as the baseline. The "
            "iterative plan was flown by mission_bridge on this repository's simulated vehicle "
            f"(MAVSDK server plugins, not an autopilot); every {summary['mission']['replan_every']} "
            "photos the vehicle held and view_planner re-planned the rest, with the photos taken "
            "(rendered at the vehicle's true poses by sim_camera and streamed back) among the "
            "learned predictor's images. The iterative plan as flown and the baseline were then rendered, "
            "reconstructed by the lab's chain (pycolmap, SGBM) from GNSS-noisy poses, aligned to "
            f"the true scene and scored at {summary['threshold_m']:.3f} m."],
            _run_rows(summary)),
        Section("Metrics", ["Accuracy: distance within which 90 % of the reconstructed points "
                            "lie; completeness: distance within which 80 % of the true surface "
                            "has a reconstructed point ('-': beyond the 1 m search)."],
                _metric_rows(summary)),
        Section("Re-plans in flight", ["Each re-plan as the bridge reported it: the photos taken "
                                       "by then, and the planner's predicted mean reconstructability "
                                       "of the old rest and the new one."],
                [("after photos", "what happened")]
                + [(str(r["after_photos"]), r["note"]) for r in summary["mission"]["replan_notes"]]),
        Section("Plans", figures=[(figures["plans"], "the streamed proxy (grey, by height), each "
                                                     "plan's views (by altitude) and path, and the "
                                                     "flown track")]),
        Section("Predicted and measured", figures=[(figures["maps"], "top: the spatial learned "
                                                    "predictor's reconstructability at the proxy's "
                                                    "sample points for each plan; bottom: the "
                                                    "true surface coloured by its distance to the "
                                                    "reconstruction (green: within the threshold)")]),
    ])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=None,
                        help="CityJSON scene (default: the bundled Den Haag model)")
    parser.add_argument("--crop-size", type=float, default=None,
                        help="block side in m (default 80; 200 with --full)")
    parser.add_argument("--full", action="store_true",
                        help="the whole 200 m block with a 300-image budget (about an hour here)")
    parser.add_argument("--max-images", type=int, default=None,
                        help="image budget of both plans (default 80; 300 with --full)")
    parser.add_argument("--predictor", default="learned_images",
                        help="the iterative planner's predictor (default learned_images)")
    parser.add_argument("--planning-time", type=float, default=60.0,
                        help="the iterative planner's search time limit (s)")
    parser.add_argument("--altitude", type=float, default=60.0,
                        help="flight altitude of the plans (m above the map origin)")
    parser.add_argument("--max-altitude", type=float, default=120.0,
                        help="highest altitude the baseline grid may climb to (m)")
    parser.add_argument("--sample-spacing", type=float, default=3.0)
    parser.add_argument("--replan-every", type=int, default=25,
                        help="re-plan the rest of the flight every this many photos (0 = never)")
    parser.add_argument("--replan-time", type=float, default=15.0,
                        help="search time of each re-plan (s; the vehicle holds meanwhile)")
    parser.add_argument("--speed", type=float, default=10.0, help="vehicle speed (m/s)")
    parser.add_argument("--speedup", type=float, default=25.0,
                        help="simulated time runs this much faster than real time")
    parser.add_argument("--domain-id", type=int, default=None)
    parser.add_argument("--timeout-s", type=float, default=600.0)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "demo")
    args = parser.parse_args(argv)
    if args.scene is None:
        from recon_core.data import DEN_HAAG

        args.scene = DEN_HAAG
    args.crop_size = args.crop_size or (200.0 if args.full else 80.0)
    args.max_images = args.max_images or (300 if args.full else 80)
    if args.full:
        args.planning_time = max(args.planning_time, 540.0)
    summary = run(args)
    runs = summary["runs"]
    print(f"[demo] F-score: iterative {runs['iterative']['f_score']:.3f} with "
          f"{runs['iterative']['images']} images, oblique {runs['oblique']['f_score']:.3f} with "
          f"{runs['oblique']['images']}; {summary['total_s'] / 60:.1f} min")
    print(f"[demo] outputs in {summary['outputs']}: report.html, summary.md, plans.png, maps.png, "
          "preflight_bag/, mission/, photo_log.json, flight_log.csv, lab/, logs/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
