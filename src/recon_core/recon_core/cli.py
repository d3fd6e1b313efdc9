"""The ``recon`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from recon_core.errors import PlanningError, PlanningErrorCode, PredictionError
from recon_core.geometry.camera import CAMERA_PRESETS
from recon_core.geometry.meshes import SceneLoadError, load_scene
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.views_io import load_views
from recon_core.prediction.predictors import (
    PREDICTORS,
    PredictionEngine,
    PredictorOptions,
    default_predictor,
)


def _crop_arg(text: str) -> tuple[float, float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError("crop is xmin,ymin,xmax,ymax")
    return tuple(parts)


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--proxy", required=True, type=Path,
                        help="proxy mesh (OBJ/PLY/STL/GLB), CityJSON (.city.json/.zip) or "
                             "GeoJSON footprints")
    parser.add_argument("--crop", type=_crop_arg, default=None,
                        help="xmin,ymin,xmax,ymax in the file's coordinates (CityJSON: its CRS)")
    parser.add_argument("--crop-size", type=float, default=None,
                        help="keep a square block of this side (m) centred where the buildings are")
    parser.add_argument("--epsg", type=int, default=None,
                        help="projected CRS of a mesh file's coordinates (e.g. 32631, UTM 31N): "
                             "geo-references it (CityJSON names its own)")


def cmd_predict(args: argparse.Namespace) -> int:
    scene = load_scene(args.proxy, crop=args.crop, crop_size=args.crop_size, epsg=args.epsg)
    views = load_views(args.views)
    if args.points is not None:
        table = np.load(args.points)
        if table.ndim != 2 or table.shape[1] != 6:
            raise ValueError(f"{args.points} must be an N x 6 array (position, normal), "
                             f"got shape {table.shape}")
        points, normals = table[:, :3], table[:, 3:]
        lengths = np.linalg.norm(normals, axis=1)
        if np.any(lengths < 1e-6) or not np.all(np.isfinite(table)):
            raise ValueError(f"{args.points} has zero normals or non-finite values")
        normals = normals / lengths[:, None]
    else:
        samples = sample_surface(scene.mesh, args.spacing, seed=args.seed)
        points, normals = samples.positions, samples.normals
    options = PredictorOptions(weights=str(args.weights or ""), device=args.device,
                               batch_size=args.batch_size, threads=args.threads,
                               precision=args.precision, target=args.target)
    engine = PredictionEngine(scene.mesh, options=options)
    result = engine.predict(args.predictor, points, normals, views, args.max_range)
    out = {
        "predictor": args.predictor,
        "reconstructability": [float(v) for v in result.values],
        "visible_views": [int(v) for v in result.visible_views],
        "points": np.round(points, 4).tolist(),
        "normals": np.round(normals, 5).tolist(),
        "origin": list(scene.origin),
        "max_range": args.max_range,
        "compute_time_s": result.compute_time_s,
        "note": result.note,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out), encoding="utf-8")
    if result.note:
        print(f"recon predict: note: {result.note}", file=sys.stderr)
    seen = result.visible_views > 0
    print(f"{args.predictor}: {len(points)} points, {len(views)} views, "
          f"{seen.mean():.1%} seen, mean {result.values.mean():.3f}, "
          f"{result.compute_time_s:.2f} s -> {args.out}")
    return 0


def _xyz_arg(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("expected x,y,z")
    return tuple(parts)


PLAN_SUMMARY_KEYS = ("planner", "predictor", "views", "home", "points_scored")
"""Keys of the summary.json a plan folder holds (other tools write files of that name)."""


def _is_plan_folder(folder: Path) -> bool:
    try:
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and all(key in summary for key in PLAN_SUMMARY_KEYS)


def _check_replaceable(out: Path) -> None:
    """ValueError unless ``out`` is new, empty or an earlier plan (its summary.json is a
    plan's): the plan replaces the folder whole, and must not delete a folder the user keeps
    other things in (``--out .``, ``--out ~`` or the demo's out/demo by a slip)."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ValueError(f"--out {out} is a file or a link, not a plan folder")
    if out.is_dir() and any(out.iterdir()) and not _is_plan_folder(out):
        raise ValueError(f"--out {out} holds files that are not a plan (no plan's summary.json); "
                         "a plan replaces its folder whole: give a new or an earlier plan's folder")
    if out.is_dir() and Path.cwd().resolve().is_relative_to(out.resolve()):
        raise ValueError(f"--out {out} is the current directory or above it")


def cmd_plan(args: argparse.Namespace) -> int:
    import dataclasses
    import shutil
    import tempfile

    from recon_core.flight.exports import export_plan
    from recon_core.geometry.camera import CameraModel, camera_preset
    from recon_core.planning import PlanningContext, PlanRequest, plan_acquisition
    from recon_core.planning.constraints import FlightConstraints, geofence_from_geojson
    from recon_core.planning.oblique import ObliqueGridConfig
    from recon_core.planning.parameters import parse_assignments, parse_parameters_text
    from recon_core.planning.pipeline import validate_request
    from recon_core.planning.tour import TourConfig

    _check_replaceable(args.out)
    parameters = {}
    try:
        if args.params_file is not None:
            parameters.update(parse_parameters_text(args.params_file.read_text(encoding="utf-8")))
        parameters.update(parse_assignments(args.param))
    except ValueError as error:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None
    try:
        scene = load_scene(args.proxy, crop=args.crop, crop_size=args.crop_size, epsg=args.epsg)
    except SceneLoadError as error:  # as view_planner answers an unusable /proxy/mesh
        raise PlanningError(PlanningErrorCode.NO_PROXY, str(error)) from None
    camera = CameraModel.from_hfov(args.image_width, args.image_height, args.hfov)
    if args.camera:
        camera = camera_preset(args.camera).model()
    if args.gsd is not None:
        if not args.camera:
            raise ValueError("--gsd needs --camera: the height follows from the camera's focal length")
        height = camera_preset(args.camera).height_for_gsd(args.gsd / 100.0)
        # The grid's altitude is above the ground (--agl) or above the proxy's lowest point.
        args.altitude = height if args.agl else float(scene.mesh.bounds[0][2]) + height
    geofence = geofence_from_geojson(args.geofence, scene.origin) if args.geofence else []
    request = PlanRequest(
        camera=camera, planner=args.planner, predictor=args.predictor,
        constraints=FlightConstraints(args.min_altitude, args.max_altitude, args.min_distance,
                                      args.max_images, args.max_flight_time, args.speed,
                                      geofence=geofence, above_ground=args.agl),
        grid=ObliqueGridConfig(args.altitude, args.front_overlap, args.side_overlap, args.pitch,
                               follow_terrain=args.agl),
        parameters=parameters, home=None if args.home is None else np.asarray(args.home),
        tour=TourConfig(time_limit_s=args.tour_time))
    validate_request(request)  # names and parameters, before the sampling and the predictor load
    samples = sample_surface(scene.mesh, args.spacing, seed=args.seed)
    preflight = None
    if args.preflight_dir is not None:
        from recon_core.prediction.image_branch import load_preflight_dir

        preflight = load_preflight_dir(args.preflight_dir)
    options = PredictorOptions(weights=str(args.weights or ""), image_weights=str(args.image_weights or ""))
    context = PlanningContext(scene.mesh, samples, preflight=preflight, options=options)
    result = plan_acquisition(context, request)
    request = dataclasses.replace(request, home=result.path[0])  # where it takes off (maybe chosen)
    scores = result.values
    stats = {"planner": args.planner, "predictor": args.predictor, "parameters": parameters,
             "home": np.asarray(request.home).tolist(),
             "views": len(result.views), "proposed": result.proposed,
             "dropped_unsafe": result.dropped_unsafe, "climb_views": result.climb_views,
             "path_length_m": result.path_length_m, "flight_time_s": result.flight_time_s,
             "planning_time_s": result.planning_time_s, "stage_seconds": result.stage_seconds,
             "points_scored": result.points_scored,
             "mean_reconstructability": result.mean_reconstructability,
             "p10_reconstructability": result.p10_reconstructability,
             "covered_fraction": result.covered_fraction}
    # Written next to the destination and moved in whole: no partial output looks complete.
    args.out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{args.out.name}.", dir=args.out.parent))
    try:
        written = export_plan(staging, result.views, result.path, scene.origin, args.speed,
                              args.firmware, scene.mesh,
                              f"{args.planner} plan, {len(result.views)} views",
                              scores, samples.positions, geofence=geofence, stats=stats)
        if args.battery_minutes > 0:
            stats["sorties"] = _write_sorties(staging / "sorties", result.views, request, scene,
                                               context.safety, args)
        np.savez_compressed(staging / "reconstructability.npz", points=samples.positions,
                            normals=samples.normals, values=scores, predictor=args.predictor)
        (staging / "summary.json").write_text(json.dumps(stats, indent=2), encoding="utf-8")
        if args.out.exists():
            shutil.rmtree(args.out)
        staging.rename(args.out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    print(f"{args.planner}: {len(result.views)} views, {result.path_length_m:.0f} m, "
          f"~{result.flight_time_s / 60:.1f} min, mean {args.predictor} "
          f"{stats['mean_reconstructability']:.2f}, p10 {stats['p10_reconstructability']:.2f}, "
          f"{100 * (result.covered_fraction or 0.0):.0f} % of the sample points seen from two views"
          f" -> {args.out}")
    for name, path in written.items():
        print(f"  {name:6s} {args.out / path.relative_to(staging)}")
    for k, sortie in enumerate(stats.get("sorties", []), start=1):
        last = sortie["first_view"] + sortie["views"] - 1
        print(f"  sortie {k}: viewpoints {sortie['first_view']}-{last}, "
              f"~{sortie['flight_time_s'] / 60:.1f} min -> {args.out / 'sorties' / f'{k:02d}'}")
    print(f"  values {args.out / 'reconstructability.npz'}")
    return 0


def _write_sorties(directory: Path, views, request, scene, safety,
                   args: argparse.Namespace) -> list[dict]:
    """One export folder per battery sortie (flight/sorties.py), numbered from 01, cut only
    where the legs from and to home are safe."""
    from recon_core.flight.exports import export_plan
    from recon_core.flight.sorties import home_legs_ok, sortie_path, split_into_sorties

    may_begin, may_end = home_legs_ok(safety, views.positions, request.home, request.constraints)
    sorties = split_into_sorties(views, request.home, args.speed, request.photo_time_s,
                                 60.0 * args.battery_minutes, args.battery_reserve,
                                 may_begin, may_end)
    records = []
    for k, sortie in enumerate(sorties, start=1):
        part = views.subset(np.arange(sortie.start, sortie.stop))
        export_plan(directory / f"{k:02d}", part, sortie_path(part.positions, request.home),
                    scene.origin, args.speed, args.firmware,
                    title=f"sortie {k} of {len(sorties)}, {len(part)} views",
                    geofence=request.constraints.geofence)
        records.append({"first_view": sortie.start, "views": len(part),
                        "flight_time_s": sortie.flight_time_s, "path_length_m": sortie.path_length_m})
    return records


def cmd_bag_info(args: argparse.Namespace) -> int:
    from recon_core import bags

    info = bags.summary(args.bag)
    print(f"{info.path}: {info.storage}, {len(info.files)} file(s), {info.message_count} messages, "
          f"{info.duration_s:.3f} s")
    checked = bags.verify(args.bag) if args.verify else {}
    width = max([len(t.name) for t in info.topics] + [5])
    print(f"{'topic':{width}s}  {'type':36s} {'count':>7s}  durability" + ("   read decoded unknown-type"
                                                                         if args.verify else ""))
    for topic in info.topics:
        line = f"{topic.name:{width}s}  {topic.msgtype:36s} {topic.count:7d}  {topic.durability:15s}"
        if args.verify:
            c = checked.get(topic.name, {"read": 0, "decoded": 0, "unknown_type": 0})
            line += f" {c['read']:6d} {c['decoded']:7d} {c['unknown_type']:12d}"
        print(line)
    if args.verify:
        unread = {t.name: t.count - checked.get(t.name, {"read": 0})["read"] for t in info.topics}
        unknown = sorted({t.msgtype for t in info.topics if checked.get(t.name, {}).get("unknown_type")})
        if unknown:
            print(f"types not installed here (kept as raw CDR, not decoded): {', '.join(unknown)}")
        if any(unread.values()):
            print(f"error: the files hold fewer messages than metadata.yaml lists: {unread}", file=sys.stderr)
            return 1
    return 0


def cmd_bag_node(args: argparse.Namespace) -> int:
    """Becomes the recon_bag package's player or recorder (ROS 2 nodes: the core itself stays
    free of rclpy), with the rest of the command line; exec, so that Ctrl-C and SIGTERM reach
    the node itself."""
    import os

    module = {"play": "recon_bag.player", "record": "recon_bag.recorder"}[args.bag_command]
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, "-m", module, *args.node_args])


def cmd_sim_preflight_bag(args: argparse.Namespace) -> int:
    from recon_core.sim.dataset import PRESETS
    from recon_core.sim.planner_eval import scene_spec
    from recon_core.sim.preflight_bag import write_preflight_bag

    config = PRESETS[args.preset]()
    spec = scene_spec(args.scene, size_m=args.size, crop_size=args.crop_size)
    summary = write_preflight_bag(args.out, spec, config, period_s=args.period)
    print(f"{summary['images']} images of {summary['scene']} over {summary['duration_s']:.0f} s "
          f"-> {args.out}; map origin {summary['origin']}, ground at {summary['ground_z']:.2f} m")
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    from recon_core.graph_launcher import read_graph_config, run_graph

    return run_graph(read_graph_config(args.config, args.domain_id, args.log_dir))


def cmd_vehicle_sim(args: argparse.Namespace) -> int:
    from recon_core.flight import vehicle_sim

    return vehicle_sim.main(args.simulator_args, prog="recon vehicle-sim")


def cmd_sim_generate(args: argparse.Namespace) -> int:
    import dataclasses

    from recon_core.sim import dataset

    if args.config:
        config = dataset.config_from_json(args.config)
    else:
        config = dataset.PRESETS[args.preset]()
    if args.scene_file:
        name = Path(args.scene_file).name.split(".")[0].lower()
        crop_size = args.crop_size
        if crop_size is None and args.crop is None:
            crop_size = max(scene.size_m for scene in config.scenes)
            print(f"cropping {args.scene_file} to a {crop_size:g} m square around its buildings, "
                  f"the preset's scene size (--crop-size or --crop to change)")
        config = dataclasses.replace(config, scenes=[dataset.SceneSpec(
            name, "cityjson", path=str(Path(args.scene_file).resolve()), crop_size=crop_size,
            crop=args.crop)])
    print(dataset.describe(config, workers=max(1, args.workers)), flush=True)
    manifest = dataset.generate(config, args.out, workers=args.workers, ray_address=args.ray)
    print(f"{len(manifest['samples'])} sample files in {args.out} "
          f"({manifest['seconds'] / 60:.1f} min); manifest: {args.out / 'manifest.json'}")
    return 0


def cmd_sim_report(args: argparse.Namespace) -> int:
    from recon_core.sim.report import report

    print(f"report written to {report(args.directory)}")
    return 0


def cmd_sim_repeat(args: argparse.Namespace) -> int:
    from recon_core.sim.repeatability import agreement_report, format_agreement, repeat_flights

    trajectories = [name for name in args.trajectories.split(",") if name]
    repeat_flights(args.dataset, args.scene, trajectories, args.seed, args.out, args.workers)
    print(format_agreement(agreement_report(args.dataset, args.out, args.scene, trajectories)))
    print(f"written to {args.out / 'repeat.json'}")
    return 0


def cmd_sim_check(args: argparse.Namespace) -> int:
    from recon_core.sim.check import check, format_table

    result = check(args.directory)
    if result.groups:
        print(format_table(result))
    if args.directory.is_dir():
        (args.directory / "check.json").write_text(json.dumps(
            {"ok": result.ok, "problems": result.problems, "stage_seconds": result.stage_seconds,
             "groups": result.groups, "flights": result.flights, "files": result.files}, indent=1))
    for problem in result.problems:
        print(f"problem: {problem}", file=sys.stderr)
    verdict = "ok" if result.ok else f"{len(result.problems)} problems"
    print(f"{len(result.files)} sample files checked: {verdict}")
    return 0 if result.ok else 1


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from recon_core.learning.config import TrainConfig, load_config
    from recon_core.learning.train import MODEL_CARD, WEIGHTS, train

    config = load_config(args.config)
    overrides = {name: str(value) for name, value in (("dataset", args.dataset), ("out", args.out))
                 if value is not None}
    config = dataclasses.replace(config, **overrides)
    command = " ".join(["recon", *sys.argv[1:]])
    out = Path(config.out)
    if not isinstance(config, TrainConfig):  # the image branch (learning/train_images.py)
        from recon_core.learning import train_images

        record = train_images.train_images(config, resume=not args.no_resume, command=command)
        print(f"trained the image branch in {record['seconds'] / 60:.1f} min; validation Spearman "
              f"{record['val_spearman_learned_images']:.3f} (spatial alone "
              f"{record['val_spearman_learned']:.3f}) -> {out / train_images.WEIGHTS}, "
              f"{out / train_images.MODEL_CARD}")
        return 0
    record = train(config, resume=not args.no_resume, command=command)
    print(f"trained {record['epochs']} epochs in {record['seconds'] / 60:.1f} min "
          f"({record['epochs_per_hour']:.0f} epochs/hour); validation Spearman "
          + ", ".join(f"{k} {v['val_spearman']:.3f}" for k, v in record["phases"].items())
          + f" (phase 2's accuracy output {record['phases']['phase2']['val_accuracy_spearman']:.3f})"
          + f" -> {out / WEIGHTS}, {out / MODEL_CARD}")
    return 0


def cmd_eval_predictor(args: argparse.Namespace) -> int:
    from recon_core.learning.evaluate import evaluate_predictor, summary_table

    error_map = args.out.with_name(args.out.stem + "_error_map.png")
    result = evaluate_predictor(args.dataset, args.weights, split=args.split, device=args.device,
                                plot=args.out.with_suffix(".png"), error_map=error_map,
                                image_weights=args.image_weights, precision=args.precision)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1), encoding="utf-8")
    args.out.with_suffix(".md").write_text(summary_table(result), encoding="utf-8")
    for target, mean in result["mean"].items():
        rho = mean["spearman"]
        images = "" if rho["learned_images"] is None else f", learned_images {rho['learned_images']:.3f}"
        print(f"{target}: {mean['n_rows']} rows, mean Spearman learned ({result['precision']}) "
              f"{rho['learned']:.3f}{images}, "
              f"smith {rho['smith']:.3f}, visible_count {rho['visible_count']:.3f}")
    if result["image_weights"] is None:
        print("learned_images: not evaluated; name the image branch trained on these weights with "
              "--image-weights" if args.weights else "learned_images: not evaluated; no image branch ships")
    print(f"-> {args.out}, {args.out.with_suffix('.md')}, {args.out.with_suffix('.png')}, {error_map}")
    return 0


NO_PLAN_STATUS = 3
"""`recon eval planner`'s exit status when its table was written but a run found no plan (1
is Python's for an uncaught error, 2 a bad request)."""


def cmd_eval_planner(args: argparse.Namespace) -> int:
    from recon_core.sim.planner_eval import PlannerEvalConfig, evaluate_planners, scene_spec

    config = PlannerEvalConfig(
        scene=scene_spec(args.scene, size_m=args.size, crop_size=args.crop_size), proxy=args.proxy,
        planners=tuple(args.planners), predictors=tuple(args.predictors), max_images=args.max_images,
        altitude=args.altitude, grid_overlap=args.grid_overlap, planning_time_s=args.time_limit,
        planning_work_points=args.work_limit, planner_parameters=planner_assignments(args.param),
        weights=str(args.weights or ""), repeat_flights=args.repeat_flights)
    config.sim.image_width, config.sim.image_height = args.image_width, args.image_height
    report = evaluate_planners(config, args.out)
    for run in report["runs"]:
        if "error" in run:
            print(f"{run['planner']:10s} {run['predictor']:14s} no plan: error {run['error']['code']}: "
                  f"{run['error']['message']}")
            continue
        print(f"{run['planner']:10s} {run['predictor']:14s} {run['images']:5d} images flown "
              f"({run['unsafe_views']} unsafe views left out, {run['unsafe_legs']} unsafe legs)  "
              f"P {run['precision']:.3f}  R {run['recall']:.3f}  F {run['f_score']:.3f}"
              + (f"  (F over {spread['flights']} flights {spread['mean']:.3f} +- {spread['std']:.3f})"
                 if (spread := run.get("f_score_spread")) else ""))
    print(f"-> {args.out / 'eval.json'}, {args.out / 'report.md'}, "
          f"{args.out / 'completeness_maps.png'}, {args.out / 'accuracy_maps.png'}")
    return NO_PLAN_STATUS if any("error" in run for run in report["runs"]) else 0


def planner_assignments(assignments: list[str]) -> dict[str, dict]:
    """``["smith2018.max_sweeps=0", ...]`` -> ``{"smith2018": {"max_sweeps": 0}}``
    (INVALID_REQUEST when one is not PLANNER.NAME=VALUE)."""
    from recon_core.planning.parameters import parse_assignments

    by_planner: dict[str, list[str]] = {}
    for item in assignments:
        planner, dot, rest = item.partition(".")
        if not dot or not planner:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                f"--param {item!r} is not PLANNER.NAME=VALUE")
        by_planner.setdefault(planner, []).append(rest)
    try:
        return {planner: parse_assignments(items) for planner, items in by_planner.items()}
    except ValueError as error:
        raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recon", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    predict = commands.add_parser("predict", help="per-point reconstructability of a proxy "
                                                  "for a set of views")
    add_scene_arguments(predict)
    predict.add_argument("--views", required=True, type=Path, help="views file (VIEWS.json)")
    source = predict.add_mutually_exclusive_group()
    source.add_argument("--points", type=Path, default=None,
                        help="N x 6 .npy of positions and normals (default: sample the proxy)")
    source.add_argument("--spacing", type=float, default=2.0,
                        help="sample spacing on the proxy (m) when --points is not given")
    predict.add_argument("--seed", type=int, default=0, help="sampling seed")
    predict.add_argument("--predictor", default=default_predictor(), choices=sorted(PREDICTORS),
                         help="default: learned when trained weights ship, else smith")
    predict.add_argument("--weights", type=Path, default=None,
                         help="weights file of the learned predictor (default: the shipped one)")
    predict.add_argument("--device", default="auto", help="torch device: cpu, cuda or auto")
    predict.add_argument("--batch-size", type=int, default=2048, help="points per chunk")
    predict.add_argument("--threads", type=int, default=0, help="torch threads; 0 = default")
    predict.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                         help="learned: bf16 weights, or auto (bf16 on a GPU or a CPU with AMX or "
                              "AVX512-BF16)")
    predict.add_argument("--target", choices=["completeness", "accuracy"], default="completeness",
                         help="which output of the learned predictor")
    predict.add_argument("--max-range", type=float, default=120.0,
                         help="views farther than this (m) do not see a point")
    predict.add_argument("--out", required=True, type=Path, help="output JSON")
    predict.set_defaults(run=cmd_predict)

    from recon_core.planning import PLANNERS
    from recon_core.planning.parameters import describe
    plan = commands.add_parser(
        "plan", help="plan an acquisition in-process and export it",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="planner parameters (--param NAME=VALUE):\n" + "\n".join(
            f"  {e.name}:\n" + "\n".join(f"    {line}" for line in describe(e.config_type))
            for e in PLANNERS.values()))
    add_scene_arguments(plan)
    # Names are checked by the planning core, which answers with the code a goal would get.
    plan.add_argument("--planner", default="oblique",
                      help="; ".join(f"{e.name}: {e.description}" for e in PLANNERS.values()))
    plan.add_argument("--predictor", default="smith",
                      help=f"one of {', '.join(sorted(PREDICTORS))}: scores the plan (and guides "
                           "planners that use one)")
    plan.add_argument("--weights", type=Path, default=None,
                      help="weights file of the learned predictor (default: the shipped one)")
    plan.add_argument("--image-weights", type=Path, default=None,
                      help="weights file of learned_images (default: the shipped one)")
    plan.add_argument("--preflight-dir", type=Path, default=None,
                      help="pre-flight folder (recorded.json + images/) for --predictor learned_images")
    plan.add_argument("--altitude", type=float, default=60.0, help="grid flight altitude (m)")
    plan.add_argument("--front-overlap", type=float, default=0.8)
    plan.add_argument("--side-overlap", type=float, default=0.7)
    plan.add_argument("--pitch", type=float, default=45.0,
                      help="oblique pitch below the horizon (deg)")
    plan.add_argument("--min-altitude", type=float, default=20.0)
    plan.add_argument("--max-altitude", type=float, default=120.0)
    plan.add_argument("--min-distance", type=float, default=8.0,
                      help="minimum distance from viewpoints to the proxy (m)")
    plan.add_argument("--max-images", type=int, default=0, help="0 = no limit")
    plan.add_argument("--max-flight-time", type=float, default=0.0, help="seconds; 0 = no limit")
    plan.add_argument("--speed", type=float, default=8.0, help="cruise speed (m/s)")
    plan.add_argument("--home", type=_xyz_arg, default=None,
                      help="take-off and landing point x,y,z in map metres, on open ground (default: "
                           "the open ground nearest the origin with a clear climb; summary.json says where)")
    plan.add_argument("--image-width", type=int, default=800)
    plan.add_argument("--image-height", type=int, default=600)
    plan.add_argument("--hfov", type=float, default=70.0, help="horizontal field of view (deg)")
    plan.add_argument("--spacing", type=float, default=2.0,
                      help="proxy sample spacing for scoring (m)")
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--tour-time", type=float, default=2.0,
                      help="the tour's time limit (s): its solves and leg-check rounds share it")
    plan.add_argument("--firmware", choices=["px4", "ardupilot", "generic"], default="px4")
    plan.add_argument("--camera", choices=sorted(CAMERA_PRESETS), default=None,
                      help="a mapping drone's camera (docs/cameras.md); overrides --image-width, "
                           "--image-height and --hfov")
    plan.add_argument("--gsd", type=float, default=None, metavar="CM",
                      help="ground sample distance in cm/px: sets the grid's --altitude from --camera")
    plan.add_argument("--agl", action="store_true",
                      help="altitudes above the ground under each viewpoint (the proxy's terrain): "
                           "the altitude band, and the grid's --altitude, which then follows it")
    plan.add_argument("--geofence", type=Path, default=None, metavar="FENCE.geojson",
                      help="GeoJSON Polygon (WGS84 lon/lat) every viewpoint and leg stays inside; "
                           "written to the .plan's geoFence")
    plan.add_argument("--battery-minutes", type=float, default=0.0,
                      help="flight time of one battery: split the tour into sorties from home "
                           "(DIR/sorties/NN/, each with every export); 0 = one flight")
    plan.add_argument("--battery-reserve", type=float, default=0.2,
                      help="share of the battery kept in reserve (default 0.2)")
    plan.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                      help="planner parameter (repeatable); listed below")
    plan.add_argument("--params-file", type=Path, default=None,
                      help="YAML mapping of planner parameters (--param overrides it)")
    plan.add_argument("--out", required=True, type=Path, help="output directory")
    plan.set_defaults(run=cmd_plan)

    graph = commands.add_parser("graph", help="start the node graph as separate processes")
    graph.add_argument("--config", type=Path, default=Path("config/graph.yaml"),
                       help="ROS 2 parameters file with a /recon_graph section")
    graph.add_argument("--domain-id", type=int, default=None,
                       help="ROS_DOMAIN_ID (overrides the file)")
    graph.add_argument("--log-dir", type=Path, default=None, help="per-node log directory")
    graph.set_defaults(run=cmd_graph)

    sim = commands.add_parser("sim", help="simulation lab: rendered flights, photogrammetry, labels")
    sim_commands = sim.add_subparsers(dest="sim_command", required=True)
    generate = sim_commands.add_parser("generate", help="generate (or resume) a labelled dataset")
    source = generate.add_mutually_exclusive_group()
    source.add_argument("--config", type=Path, help='JSON config: {"preset": NAME, ...overrides}')
    source.add_argument("--preset", default="tiny", choices=["tiny", "default"])
    generate.add_argument("--scene-file", type=Path,
                          help="use this CityJSON model as the only scene (with the preset's flights)")
    generate.add_argument("--crop-size", type=float, default=None,
                          help="square crop of --scene-file (m), centred where its buildings are "
                               "(default: the preset's scene size)")
    generate.add_argument("--crop", type=_crop_arg, default=None,
                          help="crop box of --scene-file in its own coordinates: xmin,ymin,xmax,ymax")
    generate.add_argument("--workers", type=int, default=1, help="local worker processes")
    generate.add_argument("--ray", default=None, metavar="ADDRESS",
                          help="run the jobs on this Ray cluster (e.g. auto or ray://host:10001)")
    generate.add_argument("--out", type=Path, required=True)
    generate.set_defaults(run=cmd_sim_generate)
    report_parser = sim_commands.add_parser("report", help="plots of a generated dataset")
    report_parser.add_argument("directory", type=Path)
    report_parser.set_defaults(run=cmd_sim_report)
    check_parser = sim_commands.add_parser(
        "check", help="verify a generated dataset (checksums, label ranges, labels react to coverage)")
    check_parser.add_argument("directory", type=Path)
    check_parser.set_defaults(run=cmd_sim_check)
    repeat_parser = sim_commands.add_parser(
        "repeat", help="fly some of a dataset's flights again with another seed and say how far "
                       "its labels reproduce (the ceiling of any predictor's Spearman)")
    repeat_parser.add_argument("dataset", type=Path, help="a dataset of recon sim generate")
    repeat_parser.add_argument("--scene", required=True, help="one of the dataset's scenes")
    repeat_parser.add_argument("--trajectories", required=True,
                               help="comma-separated trajectory names of the dataset, e.g. nadir,orbit")
    repeat_parser.add_argument("--seed", type=int, default=1,
                               help="seed of the repeat (GNSS and image noise, textures); not the dataset's")
    repeat_parser.add_argument("--workers", type=int, default=1, help="local worker processes")
    repeat_parser.add_argument("--out", type=Path, required=True,
                               help="folder of the repeat flights and repeat.json")
    repeat_parser.set_defaults(run=cmd_sim_repeat)
    bag_parser = sim_commands.add_parser(
        "preflight-bag", help="render a scene's pre-flight into a rosbag2 bag of camera images and "
                              "poses (for proxy_builder source:=stream)")
    bag_parser.add_argument("--scene", required=True,
                            help="a procedural scene (FAMILY_SEED, e.g. residential_0) or a CityJSON file")
    bag_parser.add_argument("--size", type=float, default=60.0, help="procedural scene size (m)")
    bag_parser.add_argument("--crop-size", type=float, default=None, help="CityJSON crop (m)")
    bag_parser.add_argument("--preset", choices=["tiny", "default"], default="tiny",
                            help="whose pre-flight, camera and pose noise (default tiny)")
    bag_parser.add_argument("--period", type=float, default=0.5, help="seconds between photos")
    bag_parser.add_argument("--out", type=Path, required=True, help="the new bag folder")
    bag_parser.set_defaults(run=cmd_sim_preflight_bag)

    train_parser = commands.add_parser("train", help="train the learned predictor (both phases)")
    train_parser.add_argument("--config", required=True,
                              help='a preset (tiny, tiny_monotone, default, default_monotone, long_monotone, '
                                   'long_rank, paper; images_tiny, images_default: the image branch) or JSON '
                                   '{"preset": NAME, ...fields}')
    train_parser.add_argument("--dataset", type=Path, default=None, help="overrides the config's")
    train_parser.add_argument("--out", type=Path, default=None, help="overrides the config's")
    train_parser.add_argument("--no-resume", action="store_true",
                              help="start over instead of continuing the last checkpoint")
    train_parser.set_defaults(run=cmd_train)

    evaluation = commands.add_parser("eval", help="evaluate predictors or planners")
    eval_commands = evaluation.add_subparsers(dest="eval_command", required=True)
    eval_predictor = eval_commands.add_parser(
        "predictor", help="Spearman of learned, smith and visible_count with the true labels")
    eval_predictor.add_argument("--dataset", type=Path, required=True)
    eval_predictor.add_argument("--weights", type=Path, default=None,
                                help="weights file (default: the shipped model)")
    eval_predictor.add_argument("--image-weights", type=Path, default=None,
                                help="learned_images weights (default: the shipped one, when "
                                     "--weights is not given; with --weights, the learned_images "
                                     "column is empty unless this names the image branch trained "
                                     "on them)")
    eval_predictor.add_argument("--split", choices=["test", "train", "all"], default="test")
    eval_predictor.add_argument("--device", default="auto")
    eval_predictor.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                                help="the spatial network's, as recon_predictor serves it (auto: "
                                     "bf16 where the CPU has native bf16, else fp32)")
    eval_predictor.add_argument("--out", type=Path, required=True,
                                help="eval.json (next to it: its tables as .md, the hexbins as "
                                     ".png and an error map of one file as _error_map.png)")
    eval_predictor.set_defaults(run=cmd_eval_predictor)
    eval_planner = eval_commands.add_parser(
        "planner", help="plan with each planner x predictor, fly it in the simulation lab, score it")
    eval_planner.add_argument("--scene", required=True,
                              help="a procedural scene (FAMILY_SEED, e.g. industrial_0) or a CityJSON file")
    eval_planner.add_argument("--size", type=float, default=100.0,
                              help="side of a procedural scene, or crop of a CityJSON one (m)")
    eval_planner.add_argument("--crop-size", type=float, default=None,
                              help="square crop of a CityJSON scene (m), centred on its buildings")
    eval_planner.add_argument("--proxy", choices=["box", "coarse", "inter", "fine"], default="box")
    eval_planner.add_argument("--planners", nargs="+",
                              default=["oblique", "smith2018", "zhou2020", "iterative"])
    eval_planner.add_argument("--predictors", nargs="+", default=["smith"],
                              help="each planner runs with each (learned_images reads the scene's "
                                   "pre-flight, flown in the lab first)")
    eval_planner.add_argument("--max-images", type=int, default=0,
                              help="image budget of the planners that take one (0 = their own)")
    eval_planner.add_argument("--altitude", type=float, default=60.0, help="grid altitude (m)")
    eval_planner.add_argument("--grid-overlap", type=float, default=0.7,
                              help="front and side overlap of the oblique grid baseline")
    eval_planner.add_argument("--time-limit", type=float, default=0.0,
                              help="planning time limit of each optimising planner (s; 0 = none)")
    eval_planner.add_argument("--work-limit", type=int, default=0, metavar="POINTS",
                              help="planning work limit of each optimising planner: points its "
                                   "predictor scores (0 = none; repeatable, unlike --time-limit)")
    eval_planner.add_argument("--weights", type=Path, default=None,
                              help="learned's weights (default: the shipped ones), e.g. a retrained "
                                   "candidate; recorded by hash in the table's settings")
    eval_planner.add_argument("--repeat-flights", type=int, default=0, metavar="N",
                              help="fly each plan N more times with fresh noise (repeats/) and "
                                   "report the spread of its F-score; a finished table can be given them")
    eval_planner.add_argument("--image-width", type=int, default=640)
    eval_planner.add_argument("--image-height", type=int, default=480)
    eval_planner.add_argument("--param", action="append", default=[], metavar="PLANNER.NAME=VALUE",
                              help="a planner parameter, e.g. smith2018.max_sweeps=0 (repeatable)")
    eval_planner.add_argument("--out", type=Path, required=True,
                              help="folder: eval.json, report.md, completeness_maps.png, "
                                   "accuracy_maps.png, runs/ (exit status 3 when a run found no plan)")
    eval_planner.set_defaults(run=cmd_eval_planner)

    bag = commands.add_parser("bag", help="rosbag2 bags (MCAP / SQLite) recorded by ROS 2 or the graph")
    bag_commands = bag.add_subparsers(dest="bag_command", required=True)
    bag_info = bag_commands.add_parser("info", help="topics, types, counts, QoS and duration")
    bag_info.add_argument("bag", type=Path, help="the bag folder (with metadata.yaml)")
    bag_info.add_argument("--verify", action="store_true",
                          help="read every message and decode those of known types")
    bag_info.set_defaults(run=cmd_bag_info)
    bag_play = bag_commands.add_parser(
        "play", add_help=False,
        help="publish a bag with its timing and QoS (BAG [--rate R] [--loop] [--topics ...] [--clock]; "
             "--help for options)")
    bag_play.set_defaults(run=cmd_bag_node)
    bag_record = bag_commands.add_parser(
        "record", add_help=False,
        help="record topics of a running graph as a rosbag2 MCAP bag (--out BAG TOPIC ... | --all; "
             "--help for options)")
    bag_record.set_defaults(run=cmd_bag_node)

    simulator = commands.add_parser(
        "vehicle-sim", add_help=False,
        help="run the simulated MAVLink vehicle (a simulator, not an autopilot); --help for options")
    simulator.set_defaults(run=cmd_vehicle_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "vehicle-sim":
        args.simulator_args = extra  # the simulator parses its own options
    elif args.command == "bag" and args.bag_command in ("play", "record"):
        args.node_args = extra  # so do the player and the recorder
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return args.run(args)
    except (PredictionError, PlanningError) as error:  # the code a node would answer with
        print(f"recon {args.command}: error {error.code.name}: {error.message}", file=sys.stderr)
        return 2
    except (SceneLoadError, ValueError, OSError) as error:
        print(f"recon {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
