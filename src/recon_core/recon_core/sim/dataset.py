"""`recon sim generate`: scenes x trajectories -> rendered flights -> real reconstructions ->
ground truth -> one labelled sample file per (scene, proxy level, trajectory).

Work is split into independent *flight jobs* (one scene, one trajectory): render, reconstruct,
evaluate, then label the sample points of every proxy level. A scene's proxies (the Inter one
needs its own rapid pre-flight reconstruction) are built once by a *scene job* first. Every
stage writes its outputs before the next starts and is skipped when they exist, so an
interrupted run resumes where it stopped. Jobs run sequentially, on local processes
(``workers``) or on a Ray cluster (``ray_address``): the same functions either way.

Layout of the output directory::

    format.json                    the dataset format, written when the dataset is started
    config.json                    the SimConfig it is made with
    manifest.json                  config, versions, one entry per sample file, checksums
                                   (written last: the dataset is finished)
    logs/generate.log
    scenes/<scene>/scene.ply, materials.npy, truth_samples.npz, proxy_<level>.ply
    flights/<scene>/<trajectory>/images/*.png, depth/*.npz (true z-depth, float16, 0 = sky),
                                 views.json, recorded.json, recon/, truth.npz (aligned
                                 cloud and its errors), quality.json (georeferencing error,
                                 GSD, percentiles, precision, recall, F-score)
    samples/<scene>__<level>__<trajectory>.npz
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from recon_core.atomic_files import atomic_path, write_json_atomically
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.sampling import SamplePoints, sample_surface
from recon_core.geometry.views_io import load_views, save_views
from recon_core.geometry.visibility import RayCaster, VisibilityConfig, compute_visibility
from recon_core.metrics import quality_from_distances
from recon_core.photogrammetry.height_field import proxy_from_points
from recon_core.photogrammetry.reconstruct import (
    Reconstruction,
    ReconstructionConfig,
    reconstruct,
)
from recon_core.prediction.heuristics import smith_reconstructability
from recon_core.sim.labels import (
    ALIGNMENT_VERSION,
    accuracy_target,
    align_to_truth,
    completeness_target,
    evaluate,
    ground_sample_distance,
    sky_exposed,
    threshold_for_gsd,
)
from recon_core.sim.proxies import make_proxy
from recon_core.sim.render import (
    IMAGE_DEGRADATION_PRESETS,
    POSE_NOISE_PRESETS,
    RenderConfig,
    Renderer,
    perturb_poses,
)
from recon_core.sim.scenes import SimScene, generate_scene, scene_from_cityjson
from recon_core.sim.seeds import stream
from recon_core.sim.trajectories import TrajectorySpec, make_trajectory

log = logging.getLogger("recon.sim")
FORMAT_VERSION = 6
"""2: clouds aligned to the truth before evaluation, true depth per image, pre-flight images
and poses in every sample file, per-scene splits, thresholds from the resolution.
3: reconstructions whose dense search range ignores two-view tie points
(ReconstructionConfig.scene_height_min_track); the labels and Inter proxies change with it.
4: image pairs also between views whose axes differ by more than 60 deg
(ReconstructionConfig.pair_wide_partners), so facade views register; labels and Inter
proxies change with it (the close partners' ties are also broken in a stable order now,
which changes some pairs of noise-free grids).
5: a reconstruction is judged by its dense cloud only when that holds more points than its
tie points inside the scene (Reconstruction.evaluated_points; before: whenever it held any);
the labels and Inter proxies of flights whose dense stage fused fewer points change with it.
6: the dense stage matches every stereo pair (photogrammetry.reconstruct.stereo_pair: the
search starts at 0 on a shifted, padded right image, and a range wider than the cap keeps the
tie points'); before, pairs whose disparities ran past 0.7 of the row were dropped (half of
a 70 % oblique grid's). Labels and Inter proxies change with it (README, "Format 6")."""
FORMAT_FILE = "format.json"
"""Written when a dataset is started, so an unfinished one is not finished by another chain."""


@dataclass
class SceneSpec:
    """One scene of a dataset."""

    name: str
    family: str
    """A procedural family (recon_core.sim.scenes.FAMILIES) or "cityjson"."""
    seed: int = 0
    size_m: float = 120.0
    """Side of a procedural scene's square (m)."""
    path: str | None = None
    """CityJSON file, for family "cityjson"."""
    crop_size: float | None = None
    """Square crop of a CityJSON model (m), centred where its buildings are."""
    crop: tuple[float, float, float, float] | None = None
    """Crop box (xmin, ymin, xmax, ymax) of a CityJSON model in the file's own coordinates;
    wins over crop_size."""


@dataclass
class SimConfig:
    """What a dataset contains and how it is made."""

    scenes: list[SceneSpec]
    trajectories: list[TrajectorySpec]
    proxy_levels: tuple[str, ...] = ("fine", "inter", "coarse", "box")
    image_width: int = 800
    image_height: int = 600
    hfov_deg: float = 70.0
    pose_noise: str = "gnss"
    """A key of POSE_NOISE_PRESETS: none, rtk, gnss."""
    image_degradation: str = "camera"
    """A key of IMAGE_DEGRADATION_PRESETS: none, camera."""
    sample_spacing: float = 1.0
    """Spacing of the proxy sample points that get labels (m)."""
    truth_spacing: float = 0.25
    """Spacing of the true-surface samples that completeness is measured on (m)."""
    completeness_threshold: float | None = None
    """A true sample is reconstructed when a point lies within this distance (m); also the
    precision / F-score threshold. None: labels.THRESHOLD_GSD ground sample distances of the
    first trajectory at its altitude (the paper's 10 cm, scaled to this resolution)."""
    max_range: float = 120.0
    """Visibility range for the incidence and the baselines (m)."""
    max_evaluated_points: int = 20_000_000
    """Reconstructed points evaluated per flight, a memory guard (a seeded random subset beyond
    this). Every point counts: a 10 % subset (the old 400 k cap on a 3.8 M point flight) left
    2 of 3 proxy points without a phase-1 label and made the true surface look 5x less
    complete than it was."""
    test_families: tuple[str, ...] = ("industrial",)
    """Families held out for testing: their samples are marked split = "test"."""
    test_scenes: tuple[str, ...] = ()
    """Scenes (by name) held out for testing as well, e.g. a real city block."""
    preflight: TrajectorySpec = field(default_factory=lambda: TrajectorySpec(
        "preflight", "oblique", altitude=80.0, front_overlap=0.5, side_overlap=0.5))
    """The rapid pre-flight reconstructed into the Inter proxy."""
    reconstruction: ReconstructionConfig = field(default_factory=ReconstructionConfig)
    seed: int = 0

    @property
    def camera(self) -> CameraModel:
        return CameraModel.from_hfov(self.image_width, self.image_height, self.hfov_deg)

    @property
    def reference_gsd_m(self) -> float:
        """Ground sample distance (m/px) of the first trajectory at its altitude, at nadir."""
        return ground_sample_distance(self.trajectories[0].altitude, self.camera.fx)

    @property
    def threshold_m(self) -> float:
        """The completeness / precision threshold every label and quality.json uses."""
        if self.completeness_threshold is not None:
            return float(self.completeness_threshold)
        return threshold_for_gsd(self.reference_gsd_m)

    def split_of(self, scene: SceneSpec) -> str:
        test = scene.family in self.test_families or scene.name in self.test_scenes
        return "test" if test else "train"


def _tiny() -> SimConfig:
    return SimConfig(
        scenes=[SceneSpec("residential_0", "residential", seed=0, size_m=60.0)],
        trajectories=[TrajectorySpec("nadir", "nadir", altitude=40.0, front_overlap=0.6,
                                     side_overlap=0.5),
                      TrajectorySpec("oblique", "oblique", altitude=40.0, front_overlap=0.6,
                                     side_overlap=0.5, margin_m=5.0)],
        proxy_levels=("fine", "inter", "box"), image_width=400, image_height=300,
        sample_spacing=2.0, truth_spacing=0.5, max_range=100.0, test_families=(),
        preflight=TrajectorySpec("preflight", "oblique", altitude=60.0, front_overlap=0.5,
                                 side_overlap=0.5, margin_m=5.0))


def _default() -> SimConfig:
    """About 6,300 images at 640 x 480: 8 procedural scenes (2 per family) and a Den Haag
    block, each flown 4 ways (oblique grid, nadir grid, orbit, perturbed grid) plus the Inter
    pre-flight. The industrial family and the Den Haag block are the test split, so a real
    city stays unseen by training, as a user's city will be. A 90 %-overlap grid (3,200 of
    the earlier preset's 8,755 images) gave way to a nadir grid: a tenth of the images, and
    the facade-blind case the labels need."""
    from recon_core.data import DEN_HAAG

    families = ("downtown", "residential", "campus", "industrial")
    scenes = [SceneSpec(f"{family}_{seed}", family, seed=seed, size_m=100.0)
              for family in families for seed in range(2)]
    scenes.append(SceneSpec("denhaag_0", "cityjson", path=str(DEN_HAAG), crop_size=100.0))
    trajectories = [
        TrajectorySpec("oblique70", "oblique", altitude=60.0, front_overlap=0.7, side_overlap=0.7,
                       margin_m=10.0),
        TrajectorySpec("nadir", "nadir", altitude=60.0, front_overlap=0.7, side_overlap=0.6,
                       margin_m=10.0),
        TrajectorySpec("orbit", "orbit", altitude=45.0, orbit_views=36, orbit_rings=2),
        TrajectorySpec("perturbed", "perturbed", altitude=60.0, front_overlap=0.7,
                       side_overlap=0.7, margin_m=10.0, seed=1),
    ]
    preflight = TrajectorySpec("preflight", "oblique", altitude=90.0, front_overlap=0.5,
                               side_overlap=0.5, margin_m=10.0)
    return SimConfig(scenes=scenes, trajectories=trajectories, image_width=640, image_height=480,
                     preflight=preflight, test_scenes=("denhaag_0",))


PRESETS: dict[str, Callable[[], SimConfig]] = {"tiny": _tiny, "default": _default}
"""Named dataset configurations: ``tiny`` runs in CI, ``default`` is the training set."""


def config_from_json(path: Path) -> SimConfig:
    """A SimConfig from JSON: {"preset": name, ...overrides} or every field spelled out."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    base = dataclasses.asdict(PRESETS[data.pop("preset")]()) if "preset" in data else {}
    base.update(data)
    return _config_from_dict(base)


def _config_from_dict(data: dict) -> SimConfig:
    data = dict(data)
    data["scenes"] = [SceneSpec(**s) for s in data["scenes"]]
    data["trajectories"] = [TrajectorySpec(**t) for t in data["trajectories"]]
    if "preflight" in data:
        data["preflight"] = TrajectorySpec(**data["preflight"])
    if "reconstruction" in data:
        data["reconstruction"] = ReconstructionConfig(**data["reconstruction"])
    data["proxy_levels"] = tuple(data.get("proxy_levels", SimConfig.proxy_levels))
    data["test_families"] = tuple(data.get("test_families", ()))
    data["test_scenes"] = tuple(data.get("test_scenes", ()))
    return SimConfig(**data)


# --- scenes ------------------------------------------------------------------------------------

def load_sim_scene(spec: SceneSpec) -> SimScene:
    if spec.family == "cityjson":
        if not spec.path:
            raise ValueError(f"scene {spec.name}: family cityjson needs a path")
        scene = scene_from_cityjson(spec.path, crop_size=spec.crop_size,
                                    crop=tuple(spec.crop) if spec.crop is not None else None)
        return dataclasses.replace(scene, name=spec.name)
    return dataclasses.replace(generate_scene(spec.family, spec.seed, spec.size_m), name=spec.name)


def _scene_dir(out: Path, spec: SceneSpec) -> Path:
    return out / "scenes" / spec.name


def build_scene(out: Path, spec: SceneSpec, config: SimConfig) -> None:
    """The true scene, its true-surface samples and its proxies (Inter from a pre-flight)."""
    directory = _scene_dir(out, spec)
    directory.mkdir(parents=True, exist_ok=True)
    scene = load_sim_scene(spec)
    if not (directory / "scene.ply").exists():
        np.save(directory / "materials.npy", scene.face_material)
        scene.mesh.export(directory / "scene.ply")
    if not (directory / "truth_samples.npz").exists():
        truth = sample_surface(scene.mesh, config.truth_spacing, seed=config.seed)
        seen = sky_exposed(RayCaster(scene.mesh), truth.positions, truth.normals)
        log.info("scene %s: %d true-surface samples, %d hidden from the sky dropped",
                 spec.name, int(seen.sum()), int((~seen).sum()))
        truth = truth.subset(seen)
        np.savez_compressed(directory / "truth_samples.npz", positions=truth.positions,
                            normals=truth.normals, faces=truth.face_index)
    for level in config.proxy_levels:
        target = directory / f"proxy_{level}.ply"
        if target.exists():
            continue
        if level == "inter":
            proxy = _inter_proxy(out, scene, config)
        else:
            proxy = make_proxy(scene, level, seed=stream(config.seed, spec.name, level, "proxy"))
        proxy.export(target)
        log.info("scene %s: proxy %s with %d faces", spec.name, level, len(proxy.faces))


def _inter_proxy(out: Path, scene: SimScene, config: SimConfig) -> trimesh.Trimesh:
    """Mesh of the reconstruction of a rapid, sparse oblique pre-flight (paper: Inter)."""
    flight = out / "flights" / scene.name / config.preflight.name
    reconstruction = fly_and_reconstruct(flight, scene, config.preflight, config)
    points = reconstruction.evaluated_points(scene.extent)
    try:
        return proxy_from_points(points, ground_z=scene.ground_z)
    except ValueError as error:
        raise ValueError(f"scene {scene.name}: the pre-flight reconstruction ({reconstruction.stats}) "
                         f"cannot make an Inter proxy: {error}") from error


# --- flights -----------------------------------------------------------------------------------

def plan_flight(directory: Path, scene: SimScene, spec: TrajectorySpec, config: SimConfig) -> None:
    """Write the trajectory's true poses (views.json) and the flight log's (recorded.json),
    once: a resumed flight keeps the poses it started with."""
    directory.mkdir(parents=True, exist_ok=True)
    views_path, recorded_path = directory / "views.json", directory / "recorded.json"
    if not views_path.exists():
        views = make_trajectory(scene, config.camera, spec)
        recorded = recorded_poses(views, scene.name, spec.name, config)
        save_views(recorded_path, recorded, kind="recorded", pose_noise=config.pose_noise)
        save_views(views_path, views, kind="true", trajectory=dataclasses.asdict(spec))


def fly_and_reconstruct(directory: Path, scene: SimScene, spec: TrajectorySpec, config: SimConfig):
    """Render the trajectory (resuming per image), then reconstruct it (once)."""
    plan_flight(directory, scene, spec, config)
    return reconstruct_flight(directory, scene, config)


def reconstruct_flight(directory: Path, scene: SimScene, config: SimConfig):
    """Render ``directory``/views.json (the true poses; resuming per image), then reconstruct
    from ``directory``/recorded.json (the flight log's poses), once."""
    views = load_views(directory / "views.json")  # as a resume sees them
    recorded = load_views(directory / "recorded.json")
    started = time.perf_counter()
    images, rendered = render_flight(directory, scene, views, config)
    if rendered:
        record_stage_time(directory, "render", time.perf_counter() - started, images=rendered)
    recon_dir = directory / "recon"
    if (recon_dir / "reconstruction.npz").exists():
        return load_reconstruction(recon_dir, recorded.camera)
    started = time.perf_counter()
    reconstruction = reconstruct(images, recorded, recon_dir, config.reconstruction,
                                 dense_extent=scene.extent)
    save_reconstruction(recon_dir, reconstruction)
    record_stage_time(directory, "reconstruct", time.perf_counter() - started, **{
        f"reconstruct_{stage}": seconds for stage, seconds in reconstruction.timings.items()})
    log.info("%s: reconstructed %d images -> %d sparse, %d dense points in %.0f s", directory,
             len(images), len(reconstruction.sparse_points), len(reconstruction.dense_points),
             time.perf_counter() - started)
    return reconstruction


def recorded_poses(views: ViewSet, scene: str, flight: str, config: SimConfig) -> ViewSet:
    """The flight log's poses: the true ones with pose noise drawn from the flight's own
    stream, so no two scenes or flights share their errors."""
    rng = stream(config.seed, scene, flight, "pose_noise")
    return perturb_poses(views, POSE_NOISE_PRESETS[config.pose_noise], rng)


def save_reconstruction(directory: Path, reconstruction: Reconstruction) -> None:
    """reconstruction.npz (arrays) and reconstruction.json (timings, stats); the npz last, as
    the marker that the stage is done."""
    (directory / "reconstruction.json").write_text(json.dumps(
        {"timings": reconstruction.timings, "stats": reconstruction.stats}, indent=1, default=float))
    with atomic_path(directory / "reconstruction.npz") as partial:
        np.savez_compressed(partial, sparse_points=reconstruction.sparse_points,
                            sparse_track_length=reconstruction.sparse_track_length,
                            sparse_reprojection_error=reconstruction.sparse_reprojection_error,
                            dense_points=reconstruction.dense_points,
                            view_positions=reconstruction.views.positions,
                            view_rotations=reconstruction.views.rotations,
                            registered=reconstruction.registered)


def load_reconstruction(directory: Path, camera: CameraModel) -> Reconstruction:
    meta = json.loads((directory / "reconstruction.json").read_text())
    with np.load(directory / "reconstruction.npz") as data:
        return Reconstruction(
            data["sparse_points"], data["sparse_track_length"], data["sparse_reprojection_error"],
            data["dense_points"], ViewSet(data["view_positions"], data["view_rotations"], camera),
            data["registered"], meta["timings"], meta["stats"])


def record_stage_time(flight: Path, stage: str, seconds: float, **extra) -> None:
    """Add one stage's wall time, and its counts (``extra``), to the flight's timings.json
    (what `recon sim check` sums and the README quotes). Both accumulate: a render resumed
    after an interruption adds its images and seconds (an interrupted stage records nothing)."""
    path = flight / "timings.json"
    timings = json.loads(path.read_text()) if path.exists() else {}
    for key, value in {stage: seconds, **extra}.items():
        timings[key] = timings.get(key, 0) + value
    path.write_text(json.dumps(timings, indent=1))


def render_flight(directory: Path, scene: SimScene, views: ViewSet, config: SimConfig
                  ) -> tuple[list[Path], int]:
    """Images at the true poses in ``directory``/images, their true depth in
    ``directory``/depth, and how many were rendered now (existing pairs are kept)."""
    (directory / "images").mkdir(parents=True, exist_ok=True)
    (directory / "depth").mkdir(parents=True, exist_ok=True)
    paths = [directory / "images" / f"{index:05d}.png" for index in range(len(views))]
    todo = [i for i, path in enumerate(paths) if not (path.exists() and depth_path(path).exists())]
    if todo:
        render_config = RenderConfig(degradation=IMAGE_DEGRADATION_PRESETS[config.image_degradation],
                                     texture_seed=config.seed)
        renderer = Renderer(scene, render_config)
        for index in tqdm(todo, desc=f"render {scene.name}/{directory.name}", leave=False):
            rng = stream(config.seed, scene.name, directory.name, index, "image")
            image = renderer.render(views.positions[index], views.rotations[index], views.camera, rng)
            save_depth(depth_path(paths[index]), image.depth)
            cv2.imwrite(str(paths[index]), cv2.cvtColor(image.image, cv2.COLOR_RGB2BGR))
    return paths, len(todo)


def depth_path(image: Path) -> Path:
    """Where the true depth of a rendered image lives: ../depth/<same stem>.npz."""
    return image.parent.parent / "depth" / f"{image.stem}.npz"


def save_depth(path: Path, depth: np.ndarray) -> None:
    """True z-depth (m along the optical axis) as float16, 0 where the ray meets nothing or
    meets it beyond float16's range (65 km, e.g. a ray along a ground plane to the horizon):
    exact pixel correspondences between images for the image-feature network (6 cm steps at
    100 m, a fraction of a pixel at these resolutions)."""
    near = np.isfinite(depth) & (depth <= np.finfo(np.float16).max)
    stored = np.where(near, depth, 0.0).astype(np.float16)
    with atomic_path(path) as partial:
        np.savez_compressed(partial, depth=stored)


def load_depth(path: Path) -> np.ndarray:
    """The depth map save_depth wrote, float32, with inf where the ray met nothing."""
    with np.load(path) as data:
        depth = data["depth"].astype(np.float32)
    depth[depth <= 0] = np.inf
    return depth


def label_flight(out: Path, scene_spec: SceneSpec, spec: TrajectorySpec, config: SimConfig) -> list[dict]:
    """Everything for one (scene, trajectory): reconstruct, evaluate, label every proxy level."""
    scene = load_sim_scene(scene_spec)
    flight = out / "flights" / scene.name / spec.name
    reconstruction = fly_and_reconstruct(flight, scene, spec, config)
    views = load_views(flight / "views.json")
    truth_file = np.load(_scene_dir(out, scene_spec) / "truth_samples.npz")
    truth_path = flight / "truth.npz"
    points = reconstruction.evaluated_points(scene.extent)  # the ground beyond is not the scene
    if len(points) > config.max_evaluated_points:
        keep = np.random.default_rng(config.seed).choice(len(points), config.max_evaluated_points,
                                                         replace=False)
        points = points[np.sort(keep)]
    alignment_path = flight / "alignment.json"
    if truth_path.exists() and _aligned_by_another_version(alignment_path):
        log.info("%s: aligned by an older align_to_truth, aligning and labelling again", flight)
        for stale in [truth_path, flight / "quality.json",
                      *(out / "samples" / f"{scene.name}__{level}__{spec.name}.npz"
                        for level in config.proxy_levels)]:
            stale.unlink(missing_ok=True)
    if truth_path.exists():
        with np.load(truth_path) as stored:
            points, accuracy, completeness = (stored["points"].astype(float), stored["accuracy"],
                                              stored["completeness"])
        georeferencing = json.loads(alignment_path.read_text())
    else:
        started = time.perf_counter()
        # Score the reconstruction, not its georeferencing: move the cloud onto the truth
        # first (README, ground truth) and report what the move was.
        alignment = align_to_truth(points, scene.mesh, seed=config.seed)
        points = alignment.apply(points)
        georeferencing = alignment.as_dict()
        alignment_path.write_text(json.dumps(georeferencing, indent=1))
        truth = evaluate(points, scene.mesh, truth_file["positions"], config.threshold_m)
        # float32 (sub-mm here, half the disk); labelled as stored, so a resume is identical
        points = points.astype(np.float32).astype(float)
        accuracy = truth.accuracy_m.astype(np.float32)
        completeness = truth.completeness_m.astype(np.float32)
        with atomic_path(truth_path) as partial:
            np.savez_compressed(partial, points=points.astype(np.float32), accuracy=accuracy,
                                completeness=completeness)
        record_stage_time(flight, "evaluate", time.perf_counter() - started, evaluated_points=len(points))
    if not (flight / "quality.json").exists():
        write_quality(flight / "quality.json", accuracy, completeness, config.threshold_m,
                      georeferencing=georeferencing, reconstruction=reconstruction,
                      gsd_m=flight_gsd(views, scene.ground_z))
    preflight = _preflight_record(out, scene, config)
    entries = []
    for level in config.proxy_levels:
        target = out / "samples" / f"{scene.name}__{level}__{spec.name}.npz"
        if not target.exists():
            started = time.perf_counter()
            proxy = trimesh.load(_scene_dir(out, scene_spec) / f"proxy_{level}.ply", force="mesh")
            _write_samples(target, proxy, views, points, accuracy, truth_file["positions"],
                           completeness, flight, config, preflight)
            record_stage_time(flight, "label", time.perf_counter() - started)
        entries.append(_manifest_entry(out, target, scene_spec, level, spec, config))
    return entries


def _aligned_by_another_version(alignment_path: Path) -> bool:
    if not alignment_path.exists():
        return True
    return json.loads(alignment_path.read_text()).get("version") != ALIGNMENT_VERSION


def write_quality(path: Path, accuracy: np.ndarray, completeness: np.ndarray, threshold: float,
                  georeferencing: dict | None = None, reconstruction: Reconstruction | None = None,
                  gsd_m: float | None = None) -> None:
    """The flight's summary: accuracy and completeness percentiles (m; null = beyond the
    completeness search radius), precision, recall and F-score at ``threshold``, after the
    alignment to the truth whose size ``georeferencing`` gives; the images that registered
    and the flight's median ground sample distance."""
    quality = dataclasses.asdict(quality_from_distances(accuracy, completeness, threshold))
    for key in ("accuracy", "completeness"):
        quality[f"{key}_percentiles_m"] = {str(q): (float(v) if np.isfinite(v) else None)
                                           for q, v in quality.pop(key).items()}
    if georeferencing is not None:
        quality["georeferencing"] = georeferencing
    if reconstruction is not None:
        quality["images"] = len(reconstruction.registered)
        quality["registered_images"] = reconstruction.num_registered
    if gsd_m is not None:
        quality["gsd_m"] = gsd_m
    path.write_text(json.dumps(quality, indent=1))


def flight_gsd(views: ViewSet, ground_z: float) -> float:
    """Median ground sample distance (m/px) of a flight: each view's distance along its
    optical axis to the ground plane (capped at 300 m for near-horizontal views) over fx."""
    down = -views.optical_axes[:, 2]
    height = views.positions[:, 2] - ground_z
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(down > 0.05, height / down, 300.0)
    return ground_sample_distance(float(np.median(np.clip(depth, 1.0, 300.0))), views.camera.fx)


def _preflight_record(out: Path, scene: SimScene, config: SimConfig) -> dict:
    """What phase 2 of the predictor sees of a scene: its pre-flight's images, their true depth
    and the poses the flight log recorded (the network gets what a real pre-flight gives)."""
    flight = out / "flights" / scene.name / config.preflight.name
    if not (flight / "recorded.json").exists():
        return {}
    recorded = load_views(flight / "recorded.json")
    images = [flight / "images" / f"{i:05d}.png" for i in range(len(recorded))]
    root = out
    return {"preflight_image_paths": np.array([str(p.relative_to(root)) for p in images]),
            "preflight_depth_paths": np.array([str(depth_path(p).relative_to(root)) for p in images]),
            "preflight_view_positions": recorded.positions,
            "preflight_view_quaternions": recorded.quaternions}


def proxy_samples(proxy: trimesh.Trimesh, spacing: float, seed: int,
                  caster: RayCaster | None = None) -> SamplePoints:
    """The proxy's sample points that some flight could see. What the proxy itself hides from
    the sky (terrain running on under its buildings, party walls) carries nothing to learn."""
    samples = sample_surface(proxy, spacing, seed=seed)
    caster = caster or RayCaster(proxy)
    return samples.subset(sky_exposed(caster, samples.positions, samples.normals))


def _write_samples(target: Path, proxy: trimesh.Trimesh, views: ViewSet, points: np.ndarray,
                   accuracy: np.ndarray, truth_positions: np.ndarray, completeness: np.ndarray,
                   flight: Path, config: SimConfig, preflight: dict) -> None:
    caster = RayCaster(proxy)
    samples = proxy_samples(proxy, config.sample_spacing, config.seed, caster)
    visibility = compute_visibility(samples.positions, samples.normals, views, caster,
                                    VisibilityConfig(max_range=config.max_range))
    smith = smith_reconstructability(samples.positions, samples.normals, views.positions, visibility)
    image_files = sorted((flight / "images").glob("*.png"))
    images = [str(p.relative_to(target.parents[1])) for p in image_files]
    depths = [str(depth_path(p).relative_to(target.parents[1])) for p in image_files]
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as partial:  # a sample file exists only when complete
        np.savez_compressed(
            partial, points=samples.positions, normals=samples.normals,
            view_positions=views.positions, view_quaternions=views.quaternions,
            camera=np.array([views.camera.width, views.camera.height, views.camera.fx,
                             views.camera.fy, views.camera.cx, views.camera.cy]),
            incidence_indptr=visibility.indptr, incidence_views=visibility.view_index,
            accuracy_target=accuracy_target(samples.positions, points, accuracy),
            completeness_target=completeness_target(samples.positions, truth_positions,
                                                    completeness, threshold=config.threshold_m),
            smith=smith, visible_count=visibility.counts(), image_paths=np.array(images),
            depth_paths=np.array(depths), threshold_m=np.float64(config.threshold_m), **preflight)


def _manifest_entry(out: Path, target: Path, scene: SceneSpec, level: str, spec: TrajectorySpec,
                    config: SimConfig) -> dict:
    with np.load(target) as data:
        count = int(len(data["points"]))
        labelled = int(np.isfinite(data["accuracy_target"]).sum())
        views = int(len(data["view_positions"]))
    return {"file": str(target.relative_to(out)), "scene": scene.name, "family": scene.family,
            "level": level, "trajectory": spec.name, "points": count, "labelled_points": labelled,
            "views": views, "split": config.split_of(scene),
            "sha256": hashlib.sha256(target.read_bytes()).hexdigest()}


# --- running ---------------------------------------------------------------------------------

def _run(jobs: list[tuple[Callable, tuple]], workers: int, ray_address: str | None,
         desc: str) -> Iterable:
    """Results of fn(*args) for every job: in this process, local processes or Ray tasks."""
    if ray_address:
        import ray

        if not ray.is_initialized():
            ray.init(address=ray_address, log_to_driver=False)
        remote = ray.remote(_call)
        pending = [remote.remote(fn, args) for fn, args in jobs]
        with tqdm(total=len(pending), desc=desc) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                bar.update(len(done))
                yield ray.get(done[0])
    elif workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(_call, fn, args) for fn, args in jobs]
            for future in tqdm(as_completed(futures), total=len(futures), desc=desc):
                yield future.result()
    else:
        for fn, args in tqdm(jobs, desc=desc):
            yield _call(fn, args)


def _call(fn: Callable, args: tuple):
    return fn(*args)


WORKER_SECONDS_PER_IMAGE = 4.3
"""Render, reconstruct, evaluate and label, per 640 x 480 image and worker: 4.26, measured on
the 2-core AMD EPYC build machine over the first 19 flights (1,704 images, the 9 pre-flights
among them) of the format-5 default dataset on 2026-12-22, while a CI run shared the machine.
Format 1 had measured 2.2 (fewer image pairs, no incremental mapper)."""


def describe(config: SimConfig, workers: int = 1) -> str:
    """What ``generate`` will do and about how long it takes, before it starts: scenes, flights,
    images (the trajectories are planned, nothing is rendered) and an estimate from
    WORKER_SECONDS_PER_IMAGE, scaled by the pixel count."""
    images = 0
    lines = []
    for spec in config.scenes:
        scene = load_sim_scene(spec)
        counts = {t.name: len(make_trajectory(scene, config.camera, t))
                  for t in [config.preflight, *config.trajectories]}
        images += sum(counts.values())
        lines.append(f"  {spec.name} ({config.split_of(spec)}): "
                     + ", ".join(f"{name} {n}" for name, n in counts.items()))
    pixels = config.image_width * config.image_height / (640 * 480)
    minutes = images * WORKER_SECONDS_PER_IMAGE * pixels / max(workers, 1) / 60.0
    duration = f"{minutes:.0f} min" if minutes < 90 else f"{minutes / 60:.1f} h"
    head = (f"{len(config.scenes)} scenes x {len(config.trajectories)} flights plus a pre-flight each: "
            f"{images} images at {config.image_width} x {config.image_height}; thresholds "
            f"{config.threshold_m:.3f} m ({config.reference_gsd_m * 100:.1f} cm/px reference GSD); "
            f"about {duration} on {workers} worker(s) from scratch, at the measured "
            f"{WORKER_SECONDS_PER_IMAGE} worker-s per 640 x 480 image")
    return "\n".join([head, *lines])


def generate(config: SimConfig, out: Path, workers: int = 1, ray_address: str | None = None) -> dict:
    """Make (or finish) the dataset in ``out``; returns the manifest. A dataset of another
    format is not finished with this code's (its flights would mix two chains): ValueError."""
    out = Path(out)
    _check_format(out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    write_json_atomically(out / FORMAT_FILE, {"format_version": FORMAT_VERSION})
    handler = logging.FileHandler(out / "logs" / "generate.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    started = time.perf_counter()
    try:
        (out / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=1))
        list(_run([(build_scene, (out, s, config)) for s in config.scenes], workers, ray_address,
                  "scenes"))
        jobs = [(label_flight, (out, s, t, config)) for s in config.scenes for t in config.trajectories]
        entries = [entry for batch in _run(jobs, workers, ray_address, "flights") for entry in batch]
    finally:
        log.removeHandler(handler)
        handler.close()
    manifest = {"format_version": FORMAT_VERSION, "config": dataclasses.asdict(config),
                "threshold_m": config.threshold_m, "reference_gsd_m": config.reference_gsd_m,
                "versions": _versions(), "seconds": time.perf_counter() - started,
                "samples": sorted(entries, key=lambda e: e["file"])}
    write_json_atomically(out / "manifest.json", manifest)
    return manifest


def _check_format(out: Path) -> None:
    """ValueError when ``out`` holds a dataset, finished or not, of another format."""
    for name in ("manifest.json", FORMAT_FILE):
        path = out / name
        if path.exists():
            try:
                found = json.loads(path.read_text()).get("format_version")
            except (json.JSONDecodeError, AttributeError) as error:
                raise ValueError(f"{path} is unreadable ({error}): generate the dataset into a "
                                 "new folder") from error
            break
    else:
        if not (out / "config.json").exists():
            return  # a new dataset
        found = "< 4"  # unfinished, started before the format file was written
    if found != FORMAT_VERSION:
        raise ValueError(f"{out} holds a format {found} dataset; this code makes format "
                         f"{FORMAT_VERSION} (sim/dataset.py, FORMAT_VERSION): generate it "
                         "into a new folder")


def _versions() -> dict:
    import pycolmap
    import trimesh as trimesh_module

    return {"numpy": np.__version__, "opencv": cv2.__version__, "pycolmap": pycolmap.__version__,
            "trimesh": trimesh_module.__version__}
