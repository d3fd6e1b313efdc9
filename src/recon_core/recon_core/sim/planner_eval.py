"""`recon eval planner`: plan on a proxy, fly the plan in the simulation lab, score it.

Each planner x predictor plans on the proxy (as it would onsite), then the plan is checked
against the *true* scene: a proxy is inexact, and a real drone would hit what it missed, so the
views and legs the true scene makes unsafe are counted and reported, and the unsafe views are
not flown (the views at an unsafe leg's ends are: the lab does not re-route). The rest is
rendered at the true poses, reconstructed from the recorded (noisy) poses with the real chain,
aligned to the truth and evaluated against it (README, ground truth), as the dataset's flights
are. The numbers are the paper's Tables 3-8: images, flight time, accuracy and completeness at
70/80/90/95 %, precision, recall and F-score at the dataset threshold. `learned_images`
plans with the images of the scene's pre-flight, flown in the lab like the dataset's.

Every run lives in ``out/runs/<planner>__<predictor>/`` and is skipped when its result.json
exists, so an interrupted evaluation resumes; eval.json and report.md are written last. A run
whose planner finds no plan (its error code, as a planning goal would get) is reported as such
and the others go on; it is tried again by a rerun.
``out/settings.json`` records what the runs depend on (the whole configuration but the lists
of planners and predictors, and the shipped learned weights' hashes): a rerun with other
settings or other weights is refused, instead of mixing old runs into a new table.

With ``repeat_flights`` each plan is flown again in ``out/repeats/<run>__repeat<k>/``: the
same views over the same scene, with fresh pose and image noise and another reconstruction
seed, which measures how much a flight's score varies by chance alone, the yardstick for the
differences between the table's rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from recon_core.atomic_files import atomic_path, write_json_atomically, write_text_atomically
from recon_core.errors import PlanningError, PlanningErrorCode
from recon_core.geometry.camera import ViewSet
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.views_io import load_views, save_views
from recon_core.metrics import quality_from_distances
from recon_core.planning import PLANNERS, PlanningContext, PlanRequest, plan_acquisition
from recon_core.planning.constraints import FlightConstraints, SafetyChecker, flight_path, flown_path
from recon_core.planning.oblique import ObliqueGridConfig
from recon_core.planning.parameters import build_config
from recon_core.planning.tour import tour_length
from recon_core.prediction.predictors import PREDICTORS, PredictorOptions
from recon_core.sim.dataset import (
    SceneSpec,
    SimConfig,
    build_scene,
    flight_gsd,
    load_sim_scene,
    plan_flight,
    reconstruct_flight,
    recorded_poses,
    render_flight,
)
from recon_core.sim.labels import align_to_truth, evaluate
from recon_core.sim.scenes import FAMILIES

log = logging.getLogger(__name__)

PERCENTILES = ("70", "80", "90", "95")


@dataclass
class PlannerEvalConfig:
    """What `recon eval planner` compares, and on what."""

    scene: SceneSpec
    proxy: str = "box"
    """Proxy level the planners work on: fine, inter (from a pre-flight), coarse, box."""
    planners: tuple[str, ...] = ("oblique", "smith2018", "zhou2020", "iterative")
    predictors: tuple[str, ...] = ("smith",)
    """Each planner runs once per predictor (the oblique grid ignores it)."""
    max_images: int = 0
    """Image budget of the planners that fit one (0 = their own stopping rule)."""
    planning_time_s: float = 0.0
    """Wall-clock limit of each optimising planner's search (its ``time_limit_s``; 0 = none),
    so that planners are also compared at equal planning time."""
    planning_work_points: int = 0
    """Work limit of each optimising planner's search (its ``work_limit_points``: points the
    predictor scores; 0 = none): unlike the time limit, the same plans on any machine and load."""
    altitude: float = 60.0
    """Flight altitude of the oblique grid and the planners' nadir start (m above ground)."""
    grid_overlap: float = 0.7
    """Front and side overlap of the oblique grid baseline (the dataset's oblique70 flights;
    0.8 / 0.7, the planner's default, gives 950 images over a 100 m scene)."""
    min_altitude: float = 20.0
    max_altitude: float = 120.0
    min_distance_m: float = 8.0
    """Clearance the planners keep from the proxy (m)."""
    true_clearance_m: float = 5.0
    """Clearance from the *true* scene below which a view or leg counts as unsafe and is not
    flown (the dataset's trajectories use the same)."""
    sample_spacing: float = 2.0
    """Spacing of the proxy sample points that guide the planners (m)."""
    sim: SimConfig = field(default_factory=lambda: SimConfig(
        scenes=[], trajectories=[], proxy_levels=(), image_width=640, image_height=480,
        preflight=dataclasses.replace(SimConfig([], []).preflight, altitude=90.0, margin_m=10.0)))
    """Camera, pose noise, image degradation, reconstruction and truth spacing (the default
    dataset's)."""
    threshold_m: float | None = None
    """Precision / recall threshold (m); None: 3 GSD at ``altitude`` (README, thresholds)."""
    weights: str = ""
    """The `learned` predictor's weights file ("" = the shipped one), e.g. a retrained
    candidate judged before it ships; its sha256 is recorded like the shipped one's."""
    planner_parameters: dict[str, dict] = field(default_factory=dict)
    """Parameters per planner name, e.g. ``{"smith2018": {"max_sweeps": 0}}``, on top of the
    time limit; validated by the planner like any request's."""
    repeat_flights: int = 0
    """Fly each plan this many more times (fresh pose and image noise, another reconstruction
    seed; the same views, scene and textures) and report the spread of its scores. The runs do
    not depend on it, so a finished table can be given repeats."""

    def __post_init__(self):
        """Bad names and parameters get the codes a planning goal would (PlanningError); the
        evaluation's own settings a ValueError."""
        unknown = [p for p in self.planners if p not in PLANNERS]
        if unknown:
            raise PlanningError(PlanningErrorCode.UNKNOWN_PLANNER,
                                f"unknown planner(s) {unknown}; known: {sorted(PLANNERS)}")
        unknown = [p for p in self.predictors if p not in PREDICTORS]
        if unknown:
            raise PlanningError(PlanningErrorCode.UNKNOWN_PREDICTOR,
                                f"unknown predictor(s) {unknown}; known: {sorted(PREDICTORS)}")
        if self.max_images < 0:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                f"max_images must be >= 0 (0 = no limit), not {self.max_images}")
        if self.proxy not in ("fine", "inter", "coarse", "box"):
            raise ValueError(f"unknown proxy level {self.proxy!r}; known: fine, inter, coarse, box")
        if not self.planning_time_s >= 0.0:
            raise ValueError(f"the planning time limit must be >= 0, not {self.planning_time_s}")
        if self.planning_work_points < 0:
            raise ValueError(f"the planning work limit must be >= 0, not {self.planning_work_points}")
        if self.repeat_flights < 0:
            raise ValueError(f"repeat_flights must be >= 0, not {self.repeat_flights}")
        if not 0.0 <= self.grid_overlap < 1.0:
            raise ValueError(f"grid overlap must be in [0, 1), not {self.grid_overlap}")
        if not self.planners or not self.predictors:
            raise ValueError("give at least one planner and one predictor")
        if self.weights and not Path(self.weights).is_file():
            raise ValueError(f"weights {self.weights} is not a file")
        unknown = [p for p in self.planner_parameters if p not in self.planners]
        if unknown:
            raise PlanningError(PlanningErrorCode.INVALID_REQUEST,
                                f"parameters for planner(s) {unknown} that this evaluation does not run")
        for planner, parameters in self.planner_parameters.items():
            try:
                build_config(PLANNERS[planner].config_type, parameters, planner=planner)  # before any work
            except ValueError as error:
                raise PlanningError(PlanningErrorCode.INVALID_REQUEST, str(error)) from None

    @property
    def threshold(self) -> float:
        if self.threshold_m is not None:
            return float(self.threshold_m)
        from recon_core.sim.labels import ground_sample_distance, threshold_for_gsd

        return threshold_for_gsd(ground_sample_distance(self.altitude, self.sim.camera.fx))


def scene_spec(scene: str, size_m: float = 100.0, crop_size: float | None = None) -> SceneSpec:
    """``family_seed`` (a procedural scene, e.g. industrial_0) or a CityJSON file."""
    path = Path(scene)
    if path.suffix.lower() in (".json", ".jsonl") or path.exists():
        if not path.exists():
            raise ValueError(f"scene file {path} does not exist")
        return SceneSpec(path.stem, "cityjson", path=str(path.resolve()), crop_size=crop_size or size_m)
    family, _, seed = scene.rpartition("_")
    if family not in FAMILIES or not seed.isdigit():
        raise ValueError(f"scene {scene!r} is neither a CityJSON file nor FAMILY_SEED with a family "
                         f"of {sorted(FAMILIES)} (e.g. industrial_0)")
    return SceneSpec(scene, family, seed=int(seed), size_m=size_m)


def _unsafe(checker: SafetyChecker, views: ViewSet, home: np.ndarray,
            constraints: FlightConstraints) -> tuple[np.ndarray, int]:
    """Which views the true scene makes unsafe, and how many legs of the path flown without
    them it makes unsafe (the bridge's `planning.constraints.flight_path` through the views
    left: the climb from the clearance above home, the tour, the return, so that the take-off
    from the ground is not counted as a leg into it). Leaving a view out joins its neighbours
    by a new leg, which is the one flown and so the one counted. The vehicle takes off from
    the true ground under ``home`` (the planner put it on the proxy's ground, which can lie
    metres off: the Box proxy's ground is flat, the Den Haag block's is not), so the climb
    is checked from there."""
    view_ok = checker.viewpoints_ok(views.positions, constraints, margin=0.0)
    if not view_ok.any():
        return ~view_ok, 0
    take_off = np.asarray(home, float).copy()
    take_off[2] = checker.terrain.height(take_off[:2])[0]
    path = flight_path(views.positions[view_ok], take_off, constraints.min_distance_to_proxy)
    legs_ok = checker.legs_ok(path[:-1], path[1:], constraints, margin=0.0)
    return ~view_ok, int((~legs_ok).sum())


def _true_constraints(config: PlannerEvalConfig, request: PlanRequest) -> FlightConstraints:
    """What the true scene is checked against: the plan's constraints with the true clearance
    (``config.true_clearance_m``) and no altitude band (the band is the planner's rule, not a
    collision)."""
    return dataclasses.replace(request.constraints, min_distance_to_proxy=config.true_clearance_m,
                               min_altitude=-np.inf, max_altitude=np.inf)


def flown_tour(positions: np.ndarray, home: np.ndarray, unsafe_views: np.ndarray, speed_m_s: float,
               photo_time_s: float) -> tuple[float, float]:
    """Length (m) and time (s) of the tour as flown: the planned views (``positions``, in
    flying order) less those the true scene makes unsafe, from ``home`` and back as the
    vehicle flies them (constraints.flown_path), at the cruise speed with a photo stop at each
    view left (the planner's own estimate, on what is flown)."""
    kept = np.asarray(positions, float)[~np.asarray(unsafe_views, bool)]
    length = tour_length(flown_path(kept, home))
    return length, length / speed_m_s + photo_time_s * len(kept)


def _with_flown_tour(stats: dict, directory: Path, config: PlannerEvalConfig, planner: str,
                     predictor: str, checker: SafetyChecker) -> dict:
    """``stats`` with the flown tour's flight_time_s, path_length_m and unsafe_legs
    recomputed from the views flown (views.json, in flying order), home and the true scene
    (``checker``), so that a resumed table does not mix definitions: runs recorded before the
    flown tour was (theirs are the planned tour's, kept as planned_*), before it included the
    climb from the ground and the descent to it, or before the climb was checked from the
    true ground."""
    flown = load_views(directory / "views.json")
    request = plan_request(config, planner, predictor)
    length, flight_time = flown_tour(flown.positions, stats["home"], np.zeros(len(flown), bool),
                                     request.constraints.speed, request.photo_time_s)
    _, unsafe_legs = _unsafe(checker, flown, np.asarray(stats["home"], float),
                             _true_constraints(config, request))
    planned = {"planned_flight_time_s": stats.get("planned_flight_time_s", stats["flight_time_s"]),
               "planned_path_length_m": stats.get("planned_path_length_m", stats["path_length_m"])}
    return {**stats, **planned, "flight_time_s": flight_time, "path_length_m": length,
            "unsafe_legs": unsafe_legs}


def _percentiles(distances: np.ndarray) -> dict[str, float | None]:
    """Distance within which q % of the values lie (nearest rank; None where that is beyond
    the search, inf)."""
    ordered = np.sort(np.asarray(distances, float))
    if len(ordered) == 0:
        return {q: None for q in PERCENTILES}
    ranks = [min(int(np.ceil(float(q) / 100 * len(ordered))) - 1, len(ordered) - 1) for q in PERCENTILES]
    return {q: (float(ordered[r]) if np.isfinite(ordered[r]) else None) for q, r in zip(PERCENTILES, ranks)}


def plan_request(config: PlannerEvalConfig, planner: str, predictor: str) -> PlanRequest:
    """What each run asks its planner for: the budget, the planning time and work limits
    (optimising planners), the oblique grid's altitude and overlap."""
    constraints = FlightConstraints(config.min_altitude, config.max_altitude, config.min_distance_m,
                                    config.max_images if PLANNERS[planner].fits_budget else 0)
    fields = {f.name for f in dataclasses.fields(PLANNERS[planner].config_type)}
    limits = {"time_limit_s": config.planning_time_s, "work_limit_points": config.planning_work_points}
    parameters = {name: value for name, value in limits.items() if value and name in fields}
    return PlanRequest(camera=config.sim.camera, planner=planner, predictor=predictor,
                       constraints=constraints,
                       parameters={**parameters, **config.planner_parameters.get(planner, {})},
                       grid=ObliqueGridConfig(flight_altitude=config.altitude,
                                              front_overlap=config.grid_overlap,
                                              side_overlap=config.grid_overlap))


def _plan(config: PlannerEvalConfig, proxy: trimesh.Trimesh, planner: str, predictor: str,
          preflight=None):
    """The plan, from the take-off site the planner picks on the proxy (``PlanRequest.home``
    unset: the open ground nearest the map origin); ``preflight`` (PreflightImages) is what
    `learned_images` reads."""
    request = plan_request(config, planner, predictor)
    samples = sample_surface(proxy, config.sample_spacing, seed=config.sim.seed)
    context = PlanningContext(proxy, samples, preflight=preflight,
                              options=PredictorOptions(weights=config.weights))
    return plan_acquisition(context, request), request


def scene_preflight(out: Path, scene, sim: SimConfig):
    """The scene's pre-flight as `learned_images` reads it: the rapid sparse oblique flight
    the Inter proxy is made from (``sim.preflight``), rendered once in ``out``/flights (for an
    Inter proxy build_scene has flown it already), its images with the flight log's poses.
    Only the images are read, so it is not reconstructed here."""
    from recon_core.prediction.image_branch import load_preflight_dir

    directory = out / "flights" / scene.name / sim.preflight.name
    plan_flight(directory, scene, sim.preflight, sim)
    render_flight(directory, scene, load_views(directory / "views.json"), sim)
    return load_preflight_dir(directory)


def failed_run(planner: str, predictor: str, code: str, message: str) -> dict:
    """A run that produced nothing to fly: its planner's error code and message, in place of
    the numbers (eval.json, report.md). Not recorded as done: a rerun tries it again."""
    return {"planner": planner, "predictor": predictor, "error": {"code": code, "message": message}}


def run_one(out: Path, config: PlannerEvalConfig, scene, proxy: trimesh.Trimesh,
            truth_samples: np.ndarray, planner: str, predictor: str, preflight=None) -> dict:
    """Plan, check against the truth, fly, reconstruct, align and score one planner x predictor
    (failed_run when the planner finds no plan, or every view of its plan is unsafe);
    ``preflight``: the scene's pre-flight images (scene_preflight), for `learned_images`."""
    name = f"{planner}__{predictor}"
    directory = out / "runs" / name
    result_path = directory / "result.json"
    if result_path.exists():
        return _with_flown_tour(json.loads(result_path.read_text()), directory, config, planner,
                                predictor, SafetyChecker(scene.mesh))
    checker = None  # the true scene's, built once there is a plan to check
    if not (directory / "views.json").exists():
        try:
            plan, request = _plan(config, proxy, planner, predictor, preflight)
        except PlanningError as error:
            log.warning("%s: %s: %s", name, error.code.name, error.message)
            return failed_run(planner, predictor, error.code.name, error.message)
        checker = SafetyChecker(scene.mesh)
        unsafe_views, unsafe_legs = _unsafe(checker, plan.views, plan.path[0],
                                            _true_constraints(config, request))
        flown = plan.views.subset(np.nonzero(~unsafe_views)[0])
        if len(flown) == 0:
            message = (f"every one of the {len(plan.views)} planned views is unsafe against the true "
                       "scene: nothing to fly")
            log.warning("%s: %s", name, message)
            return failed_run(planner, predictor, "NO_FEASIBLE_PLAN", message)
        directory.mkdir(parents=True, exist_ok=True)
        length, flight_time = flown_tour(plan.views.positions, plan.path[0], unsafe_views,
                                         request.constraints.speed, request.photo_time_s)
        plan_stats = {"planned_images": len(plan.views), "unsafe_views": int(unsafe_views.sum()),
                      "unsafe_legs": unsafe_legs, "flight_time_s": flight_time,
                      "path_length_m": length, "planned_flight_time_s": plan.flight_time_s,
                      "planned_path_length_m": plan.path_length_m,
                      "planning_time_s": plan.planning_time_s,
                      "points_scored": plan.points_scored, "home": plan.path[0].tolist(),
                      "predicted_mean": plan.mean_reconstructability}
        (directory / "plan.json").write_text(json.dumps(plan_stats, indent=1))
        save_views(directory / "recorded.json", recorded_poses(flown, scene.name, name, config.sim),
                   kind="recorded", pose_noise=config.sim.pose_noise)
        # views.json marks the run as planned, so it is written whole, last.
        with atomic_path(directory / "views.json") as partial:
            save_views(partial, flown, kind="true", planner=planner, predictor=predictor)
    plan_stats = _with_flown_tour(json.loads((directory / "plan.json").read_text()), directory,
                                  config, planner, predictor, checker or SafetyChecker(scene.mesh))
    score = score_flight(directory, scene, truth_samples, config.sim, config.threshold)
    result = {"planner": planner, "predictor": predictor, "images": score.pop("images"),
              "registered_images": score.pop("registered_images"), **plan_stats, **score}
    write_json_atomically(result_path, result)
    log.info("%s: %d images, F %.3f (P %.3f, R %.3f)", name, result["images"], result["f_score"],
             result["precision"], result["recall"])
    return result


def score_flight(directory: Path, scene, truth_samples: np.ndarray, sim: SimConfig,
                 threshold: float) -> dict:
    """Render ``directory``/views.json (the true poses), reconstruct from recorded.json (the
    flight log's), align the cloud to the truth and score it; writes truth.npz (the aligned
    points and each one's errors) beside them. The render and the reconstruction are kept,
    so a second call only scores again."""
    reconstruction = reconstruct_flight(directory, scene, sim)
    views = load_views(directory / "views.json")
    points = reconstruction.evaluated_points(scene.extent)
    alignment = align_to_truth(points, scene.mesh, seed=sim.seed)
    truth = evaluate(alignment.apply(points), scene.mesh, truth_samples, threshold)
    quality = quality_from_distances(truth.accuracy_m, truth.completeness_m, threshold)
    np.savez_compressed(directory / "truth.npz", points=alignment.apply(points).astype(np.float32),
                        accuracy=truth.accuracy_m.astype(np.float32),
                        completeness=truth.completeness_m.astype(np.float32))
    return {"images": len(views), "registered_images": reconstruction.num_registered,
            "f_score": quality.f_score, "precision": quality.precision, "recall": quality.recall,
            "accuracy_m": _percentiles(truth.accuracy_m),
            "completeness_m": _percentiles(truth.completeness_m),
            "georeferencing": alignment.as_dict(), "gsd_m": flight_gsd(views, scene.ground_z)}


REPEAT_FIELDS = ("images", "registered_images", "f_score", "precision", "recall")


def repeat_flight(out: Path, config: PlannerEvalConfig, scene, truth_samples: np.ndarray,
                  run: dict, repeat: int) -> dict:
    """Fly ``run``'s plan again as flight number ``repeat`` (>= 1) and score it: its views
    (runs/<name>/views.json) over the same scene, with the pose noise and image noise of a
    flight of another name, and the reconstruction seeded ``repeat`` further on. Resumes like a
    run (its result.json)."""
    name = f"{run['planner']}__{run['predictor']}"
    directory = out / "repeats" / f"{name}__repeat{repeat}"
    result_path = directory / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    views = load_views(out / "runs" / name / "views.json")
    directory.mkdir(parents=True, exist_ok=True)
    save_views(directory / "recorded.json", recorded_poses(views, scene.name, directory.name, config.sim),
               kind="recorded", pose_noise=config.sim.pose_noise)
    save_views(directory / "views.json", views, kind="true", planner=run["planner"],
               predictor=run["predictor"], repeat_of=name)
    reconstruction = config.sim.reconstruction
    sim = dataclasses.replace(config.sim, reconstruction=dataclasses.replace(
        reconstruction, seed=reconstruction.seed + repeat))
    score = score_flight(directory, scene, truth_samples, sim, config.threshold)
    result = {"repeat": repeat, **{key: score[key] for key in REPEAT_FIELDS},
              "georeferencing_offset_m": score["georeferencing"]["offset_norm_m"]}
    write_json_atomically(result_path, result)
    log.info("%s, flight %d: F %.3f (P %.3f, R %.3f)", name, repeat, result["f_score"],
             result["precision"], result["recall"])
    return result


def spread(values: list[float]) -> dict:
    """Mean, sample standard deviation (ddof 1; 0 for one value), min and max."""
    values = np.asarray(values, dtype=float)
    return {"flights": len(values), "mean": float(values.mean()),
            "std": float(values.std(ddof=1)) if len(values) > 1 else 0.0,
            "min": float(values.min()), "max": float(values.max())}


def run_settings(config: PlannerEvalConfig) -> dict:
    """What a table's runs depend on: the configuration less its planner and predictor lists
    (a rerun may add some) and its repeated flights, each planner's parameters under its name,
    and the sha256 of the shipped weights each learned predictor of the run loads."""
    from recon_core.prediction.models import SHIPPED_IMAGE_WEIGHTS, SHIPPED_WEIGHTS

    settings = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    settings.pop("planners")
    settings.pop("predictors")
    settings.pop("repeat_flights")
    settings["planner_parameters"] = {planner: config.planner_parameters.get(planner, {})
                                      for planner in config.planners}
    spatial = Path(config.weights) if config.weights else SHIPPED_WEIGHTS
    loads = {"learned": (spatial,), "learned_images": (SHIPPED_WEIGHTS, SHIPPED_IMAGE_WEIGHTS)}
    files = {path for name in config.predictors for path in loads.get(name, ()) if path.is_file()}
    settings["weights_sha256"] = {path.name: hashlib.sha256(path.read_bytes()).hexdigest()
                                  for path in sorted(files)}
    return settings


def check_settings(out: Path, config: PlannerEvalConfig) -> None:
    """Record the settings in ``out``/settings.json, or refuse (ValueError) when runs there
    were made with others. Planners and weights the earlier runs did not use may be added;
    with no run planned yet (an attempt that failed early) the new settings replace the old."""
    out = Path(out)
    path = out / "settings.json"
    settings = run_settings(config)
    planned = any((out / "runs").glob("*/views.json"))
    if path.exists() and planned:
        recorded = json.loads(path.read_text())
        differing = sorted(key for key in set(recorded) | set(settings)
                           if key not in ("planner_parameters", "weights_sha256")
                           and recorded.get(key) != settings.get(key))
        for key in ("planner_parameters", "weights_sha256"):
            old, new = recorded.get(key, {}), settings[key]
            if any(old.get(name, value) != value for name, value in new.items()):
                differing.append(key)
            settings[key] = old | new
        if differing:
            raise ValueError(f"{out} holds runs made with other settings ({', '.join(differing)}); "
                             "evaluate into another --out, or delete it to start over")
    elif planned:
        raise ValueError(f"{out} holds runs but no settings.json (made by an older version): "
                         "evaluate into another --out, or delete it to start over")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomically(path, settings)


def evaluate_planners(config: PlannerEvalConfig, out: Path) -> dict:
    """Every planner x predictor on one scene and proxy; writes eval.json, report.md and the
    error maps (PNG) in ``out``."""
    out = Path(out)
    check_settings(out, config)
    sim = dataclasses.replace(config.sim, scenes=[config.scene], proxy_levels=(config.proxy,))
    build_scene(out, config.scene, sim)
    scene = load_sim_scene(config.scene)
    proxy = trimesh.load(out / "scenes" / config.scene.name / f"proxy_{config.proxy}.ply", force="mesh")
    with np.load(out / "scenes" / config.scene.name / "truth_samples.npz") as data:
        truth_samples = data["positions"]
    preflight = scene_preflight(out, scene, sim) if "learned_images" in config.predictors else None
    runs = []
    for planner in config.planners:
        # The oblique grid does not look at a predictor: one run is enough.
        for predictor in (config.predictors[:1] if planner == "oblique" else config.predictors):
            runs.append(run_one(out, config, scene, proxy, truth_samples, planner, predictor,
                                preflight))
    for run in runs:
        if config.repeat_flights and "error" not in run:
            run["repeats"] = [repeat_flight(out, config, scene, truth_samples, run, repeat)
                              for repeat in range(1, config.repeat_flights + 1)]
            run["f_score_spread"] = spread([run["f_score"]] + [r["f_score"] for r in run["repeats"]])
    report = {"scene": config.scene.name, "proxy": config.proxy, "threshold_m": config.threshold,
              "runs": runs}
    scored = [run for run in runs if "error" not in run]
    if scored:
        _error_maps(out, scene, truth_samples, scored, config.threshold)
    else:  # no map of an earlier evaluation left beside a table that has none
        for kind in ("completeness", "accuracy"):
            (out / f"{kind}_maps.png").unlink(missing_ok=True)
    # Each written whole, eval.json last: a report beside it is never older than it.
    write_text_atomically(out / "report.md", report_markdown(report))
    write_json_atomically(out / "eval.json", report)
    return report


def report_markdown(report: dict) -> str:
    """The paper's Tables 3-8 layout: one row per planner x predictor."""
    def cm(value):
        return "-" if value is None else f"{100 * value:.1f}"

    lines = [f"# Planners on {report['scene']}, {report['proxy']} proxy",
             "",
             f"Threshold {report['threshold_m']:.3f} m. Accuracy / completeness: distance (cm) "
             "within which 70/80/90/95 % of the points lie; '-' = beyond the 1 m search.",
             "Unsafe: planned views and tour legs the true scene puts closer than the clearance "
             "(the take-off climb checked from the true ground under home). "
             "Unsafe views are not flown; the views at an unsafe leg's ends are. Images and "
             "flight time: the tour as flown, less the unsafe views.",
             "",
             "Registered: the images the reconstruction placed (a flight whose views connect "
             "weakly loses some, or splits into models of which the largest counts).",
             "",
             "| planner | predictor | images (registered) | unsafe views / legs | flight min | planning s "
             "| accuracy 70/80/90/95 | completeness 70/80/90/95 | precision | recall | F-score "
             "| georef. offset cm |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        if "error" in run:
            message = " ".join(run["error"]["message"].split()).replace("|", "\\|")  # one cell
            lines.append(f"| {run['planner']} | {run['predictor']} | no plan: "
                         f"{run['error']['code']}, {message} |" + " |" * 9)
            continue
        accuracy = "/".join(cm(run["accuracy_m"][q]) for q in PERCENTILES)
        completeness = "/".join(cm(run["completeness_m"][q]) for q in PERCENTILES)
        lines.append(f"| {run['planner']} | {run['predictor']} | {run['images']} "
                     f"({run['registered_images']}) | "
                     f"{run['unsafe_views']} / {run['unsafe_legs']} | {run['flight_time_s'] / 60:.1f} | "
                     f"{run['planning_time_s']:.0f} | "
                     f"{accuracy} | {completeness} | {run['precision']:.3f} | {run['recall']:.3f} | "
                     f"{run['f_score']:.3f} | {100 * run['georeferencing']['offset_norm_m']:.1f} |")
    repeated = [run for run in report["runs"] if run.get("repeats")]
    if repeated:
        lines += ["", "## The same plans flown again",
                  "",
                  "Each plan flown again with fresh pose and image noise and another reconstruction "
                  "seed (the same views, scene and textures): how much a row's score varies by "
                  "chance alone. Mean and standard deviation over all its flights, the table's own "
                  "(listed first) included.",
                  "",
                  "| planner | predictor | F-score of each flight | mean | std | registered images "
                  "| recall of each flight |",
                  "|---|---|---|---|---|---|---|"]
        for run in repeated:
            flights = [run] + run["repeats"]
            lines.append(f"| {run['planner']} | {run['predictor']} | "
                         + ", ".join(f"{f['f_score']:.3f}" for f in flights)
                         + f" | {run['f_score_spread']['mean']:.3f} | {run['f_score_spread']['std']:.3f} | "
                         + ", ".join(str(f["registered_images"]) for f in flights) + " | "
                         + ", ".join(f"{f['recall']:.3f}" for f in flights) + " |")
    return "\n".join(lines) + "\n"


ERROR_MAP_POINTS = 200_000
"""Most reconstructed points drawn per accuracy map (evenly strided): a flight's cloud holds
millions."""


def _error_maps(out: Path, scene, truth_samples: np.ndarray, runs: list[dict], threshold: float) -> None:
    """Top views per run (green within the threshold, red at twice it or beyond):
    completeness_maps.png, the true-surface samples coloured by the distance to the
    reconstruction (a hole is red); accuracy_maps.png, the reconstructed points coloured by
    their distance to the true surface (a stray point is red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def points_of(run: dict, kind: str) -> tuple[np.ndarray, np.ndarray]:
        with np.load(out / "runs" / f"{run['planner']}__{run['predictor']}" / "truth.npz") as data:
            if kind == "completeness":
                return truth_samples, data["completeness"]
            step = max(1, -(-len(data["points"]) // ERROR_MAP_POINTS))
            return data["points"][::step], data["accuracy"][::step]

    columns = min(len(runs), 4)
    rows = -(-len(runs) // columns)
    for kind, label in (("completeness", "distance of the true surface to the reconstruction (m)"),
                        ("accuracy", "distance of the reconstruction to the true surface (m)")):
        figure, axes = plt.subplots(rows, columns, figsize=(4 * columns, 4 * rows), squeeze=False)
        image = None
        for axis, run in zip(axes.ravel(), runs):
            points, distances = points_of(run, kind)
            order = np.argsort(points[:, 2])  # roofs drawn over the ground beneath them
            image = axis.scatter(points[order, 0], points[order, 1],
                                 c=np.minimum(distances[order], 2 * threshold), s=0.3, cmap="RdYlGn_r",
                                 vmin=0, vmax=2 * threshold, rasterized=True)
            axis.set_title(f"{run['planner']} / {run['predictor']}: {run['images']} images, "
                           f"F {run['f_score']:.2f}", fontsize=9)
            axis.set_aspect("equal")
            axis.set_xticks([])
            axis.set_yticks([])
        for axis in axes.ravel()[len(runs):]:
            axis.axis("off")
        figure.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8, label=label)
        figure.suptitle(f"{kind} error, {scene.name}")
        figure.savefig(out / f"{kind}_maps.png", dpi=110)
        plt.close(figure)
