"""Photogrammetry on simulated flights: rendered images + recorded poses -> point clouds.

The chain is the one a survey pipeline runs, so that labels carry real failure modes (no
analytic noise model): SIFT features, matching of pairs chosen from the recorded poses,
triangulation with the recorded poses, bundle adjustment of poses and points, a 7-dof
similarity fit of the refined camera centres to the recorded ones (georeferencing by GNSS),
then dense stereo (OpenCV SGBM on rectified pairs, its disparities refined to sub-pixel)
fused into one cloud in ``map``. Given the GNSS accuracy (``position_prior_sigma_m``), bundle
adjustment also weighs the recorded centres, as survey software does.

COLMAP (pycolmap) does features, matching, triangulation and bundle adjustment; its dense
stereo needs CUDA (pycolmap's CPU build refuses it), hence OpenCV for the dense part.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import pose_to_colmap


@dataclass
class ReconstructionConfig:
    """Settings of every stage; the defaults suit 0.3-1 Mpx drone images of a few hundred views."""

    # --- features -------------------------------------------------------------------------------
    max_num_features: int = 6000
    """SIFT keypoints kept per image (strongest first)."""
    max_image_size: int = 2000
    """Images are downscaled to this longest side for SIFT (speed on big sensors)."""
    sift_peak_threshold: float = 0.0067
    """SIFT contrast threshold (COLMAP's default); lower finds more, weaker features."""
    num_threads: int = -1
    """Worker threads for COLMAP stages (-1: all cores)."""

    # --- pair selection from the recorded poses -------------------------------------------------
    pair_max_partners: int = 10
    """Each image is matched with at most this many nearest co-visible images whose optical
    axes are within ``pair_max_angle_deg``."""
    pair_max_angle_deg: float = 60.0
    """Axis angle of the close partners: most pairs of a flight match, and best, within it."""
    pair_max_centre_distance: float = 1.0
    """Largest distance between the two frustum-centre points, in footprint radii, for the
    close partners: beyond it the images overlap too little."""
    pair_wide_partners: int = 10
    """Each image is also matched with this many nearest images whose axes differ by more
    than ``pair_max_angle_deg``: facade views (pitch 0-30 deg) match each other but reach the
    rest of a flight only through such pairs (ground and roofs seen from both sides).
    Without them the mapper left 29 of a 120-image plan's facade views unregistered (91
    registered; 115 with them, 119 with every pair matched), README "Format 4"."""
    pair_wide_max_centre_distance: float = 1.5
    """Largest frustum-centre distance, in footprint radii, of the wide-angle partners: of
    all the pairs of that plan, 19 % verified between 1 and 1.5 radii, 2 % beyond."""
    ground_z: float = 0.0
    """Height (map z) of the plane the optical axes are intersected with to find what a view
    looks at; the ENU origin of a flight usually sits on the ground."""
    default_depth_m: float = 50.0
    """Look-at distance for views whose axis does not reach the ground plane (near horizontal)."""
    max_depth_m: float = 300.0
    """Look-at distances are clipped to this (grazing views)."""

    # --- matching -------------------------------------------------------------------------------
    min_num_inliers: int = 15
    """Pairs with fewer geometrically verified matches are dropped."""
    ransac_max_error_px: float = 4.0
    """Epipolar RANSAC threshold of the two-view verification."""

    # --- pose estimation ------------------------------------------------------------------------
    pose_estimation: str = "mapper"
    """"mapper": estimate the poses from the matches (COLMAP's incremental mapper), georeference
    them by the recorded centres, and drop the images that do not register, as a real flight
    pays for weak texture and low overlap. "recorded": start from the recorded poses and
    refine them (every image takes part; only one with too few observations is dropped)."""
    mapper_min_model_share: float = 0.3
    """With the mapper, the largest model must hold this share of the images (at least 3);
    otherwise the flight counts as failed to register."""
    mapper_attempts: int = 3
    """Runs of the incremental mapper, each with the next seed, until the largest model holds
    ``mapper_min_model_share``: COLMAP's multi-threaded mapper is not deterministic, and one
    tiny-preset oblique flight in about 20 test runs registered 15 of its 120 images (README,
    "Format 5")."""

    # --- triangulation and bundle adjustment ----------------------------------------------------
    refinement_rounds: int = 3
    """Rounds of (triangulate with the current poses, bundle-adjust, align). The first uses the
    recorded poses; later ones retriangulate with refined poses, which recovers the tracks the
    noisy poses rejected; with GNSS-grade poses the model stops changing after 3."""
    initial_pose_tolerance: float = 3.0
    """Factor on the triangulation limits in the first round, at the recorded poses: GNSS/INS
    attitude errors alone move points by several pixels, and strict limits there can leave no
    image registered (seen on a Den Haag pre-flight). Bundle adjustment and the final filter
    at ``max_reprojection_error_px`` follow."""
    max_reprojection_error_px: float = 4.0
    """Triangulated points with a larger reprojection error are filtered out."""
    min_triangulation_angle_deg: float = 1.5
    """Points seen under a smaller angle are too uncertain in depth and are filtered out."""
    ba_loss_scale_px: float = 1.0
    """Scale of the Cauchy loss of bundle adjustment: bad matches get down-weighted beyond it."""
    ba_max_iterations: int = 100
    """Iterations of the Levenberg-Marquardt solver per bundle adjustment."""
    ba_function_tolerance: float = 1e-6
    """Relative cost decrease below which the solver stops (COLMAP's 0 always runs all the
    iterations, about 3x the time for the same poses here)."""
    position_prior_sigma_m: tuple[float, float] | None = None
    """(horizontal, vertical) standard deviation of the recorded camera positions (the GNSS
    accuracy, e.g. the PoseNoise the log was drawn with); given, bundle adjustment keeps the
    centres near the recorded ones with these weights (COLMAP's pose-prior adjustment; there
    are no attitude priors). A free adjustment bends a nadir block along its weak modes
    (doming): with exact poses it moved the centres by ~3 cm and sank the ground by as much,
    twice the error of the tie points triangulated with the exact poses. Priors hold exact
    poses, but they also hand the block the shape of noisy ones: a nadir block whose RTK
    heights (3 cm sigma) happened to form a 5 cm dome got a ground 9 cm too high, against 1
    cm free (mean over four RTK draws: 3.1 cm sparse error with priors, 2.3 cm free; GNSS:
    no difference). Obliques stiffen the block and both agree. None (or a single strip,
    whose roll the centres do not fix): free adjustment, the gauge held by two cameras."""
    position_prior_min_sigma_m: float = 0.005
    """Floor of the prior sigmas: exact (simulated) poses would give infinite weights."""
    min_observations_per_image: int = 15
    """An image counts as registered (its pose is refined and used) with this many
    triangulated observations; the rest keep their recorded pose and are left out of dense."""

    # --- georeferencing -------------------------------------------------------------------------
    alignment_outlier_factor: float = 3.0
    """Camera centres whose residual exceeds this multiple of the median are dropped and the
    similarity refit once (a GNSS outlier must not tilt the whole model)."""
    alignment_min_spread_ratio: float = 0.05
    """Camera centres whose across-track spread is below this fraction of the along-track one
    count as one line; the recorded attitudes then fix the roll about it."""

    # --- dense ----------------------------------------------------------------------------------
    dense: bool = True
    """Run dense stereo; off gives the sparse cloud only (labels from tie points, much faster)."""
    dense_partners: int = 2
    """Stereo partners per image (pairs are shared, so about this many pairs per image)."""
    dense_min_angle_deg: float = 4.0
    """Smallest triangulation angle of a stereo pair: below it depth is too noisy."""
    dense_max_angle_deg: float = 35.0
    """Largest triangulation angle: beyond it SGBM's fronto-parallel windows stop matching."""
    dense_ideal_angle_deg: float = 15.0
    """Partners are ranked by shared tie points times min(angle/ideal, ideal/angle): wide pairs
    match few, outlier-prone pixels, narrow ones give noisy depth."""
    dense_max_axis_angle_deg: float = 40.0
    """Largest angle between the optical axes of a stereo pair (rectification distortion)."""
    dense_min_common_points: int = 30
    """A stereo pair needs this many shared sparse points (they also bound the disparities)."""
    rectify_alpha: float = 0.0
    """cv2.stereoRectify's alpha: 0 keeps only valid pixels, 1 keeps all source pixels."""
    sgbm_block_size: int = 5
    """SGBM matching window (odd)."""
    sgbm_uniqueness_ratio: int = 10
    """SGBM: percent margin by which the best disparity must win (ambiguity rejection)."""
    sgbm_speckle_window: int = 100
    """SGBM: disparity blobs smaller than this many pixels are removed as speckles."""
    sgbm_speckle_range: int = 2
    """SGBM: largest disparity step inside one blob."""
    lr_max_diff_px: float = 1.0
    """Left-right consistency: the pair is also matched right-to-left and pixels whose two
    disparities differ by more than this are dropped; < 0 disables the check. (SGBM's own
    ``disp12MaxDiff`` had no effect in OpenCV 5.1, hence an explicit second pass.)"""
    subpixel_window: int = 13
    """Sub-pixel refinement of SGBM's disparities: Gauss-Newton steps along the epipolar line,
    with the photometric error summed over windows of this size (odd; 0 keeps SGBM's own
    estimate). SGBM's smoothness term locks its disparities to whole pixels (its parabola fit
    sees the aggregated cost, not the matching one): on a flat surface at constant disparity
    every pixel is off by the same fraction, a depth bias of up to Z^2 / (2 f B) (measured:
    0.15-0.3 px, 9 cm on the ground of a 40 m nadir flight). Refined, the bias is < 0.015 px;
    what remains is noise, which larger windows lower (0.08 px at 9, 0.06 at 13 on the
    simulator's ground) at the price of blurrier depth edges."""
    subpixel_iterations: int = 2
    """Refinement steps; each starts from the window-smoothed result of the previous one."""
    disparity_margin_px: float = 8.0
    """Search range = range of the shared sparse points' disparities, and of the same points
    moved to the lowest and highest height the scene holds, widened by this. The shared points
    alone miss what they rarely cover: on a nadir flight 99 % of them lay on the ground and
    the roofs 15-18 m up fell outside the search."""
    scene_height_rank: int = 3
    """Without given heights, the scene's height range runs from the n-th lowest to the n-th
    highest tie point of the flight (a stray point or two cannot stretch it).
    Percentiles do not work: roofs held 12 of a pre-flight's 6,686 tie points."""
    scene_height_min_track: int = 3
    """Only tie points seen in at least this many images set that range (all of them when
    fewer than 2 x scene_height_rank are). Two-view points from near-parallel rays land far
    off the scene: on a 100 m Den Haag block, 8-14 per flight lay 30-500 m below the
    ground, all with a track of 2. They put the range's low end 60-280 m down, and the
    widened search then missed the surface in many pairs (one flight: 0.73 M dense points,
    8.0 M with this rule; README, "Format 3")."""
    max_num_disparities: int = 256
    """Upper bound of the disparity search range (time and memory of SGBM)."""
    sky_min_brightness: float = 150.0
    """Sky detection (when no masks are given): grey level above this ..."""
    sky_max_texture: float = 1.5
    """... and local standard deviation (grey levels, after light smoothing) below this, in
    regions that touch the top edge of the image."""
    voxel_size_m: float = 0.05
    """The fused dense cloud keeps one averaged point per voxel of this size."""
    consistency_voxel_m: float = 0.15
    """Cell size of the multi-pair consistency vote."""
    min_pairs_per_point: int = 2
    """A dense point is kept if this many stereo pairs put points in its consistency cell
    (1 keeps everything; pairs that disagree leave outliers behind otherwise)."""

    # --- misc -----------------------------------------------------------------------------------
    seed: int = 0
    """Seed of COLMAP's RANSAC and sampling, for reproducible runs."""
    verbose: bool = False
    """Let COLMAP log to stderr (otherwise only errors)."""


@dataclass
class Reconstruction:
    """What a photogrammetry run produced, in ``map`` coordinates."""

    sparse_points: np.ndarray
    """(N, 3) triangulated tie points."""
    sparse_track_length: np.ndarray
    """(N,) number of images each tie point was measured in."""
    sparse_reprojection_error: np.ndarray
    """(N,) mean reprojection error (px) of each tie point after bundle adjustment."""
    dense_points: np.ndarray
    """(M, 3) fused dense stereo cloud (empty when dense is off)."""
    views: ViewSet
    """Refined (bundle-adjusted, georeferenced) poses; unregistered images keep the recorded."""
    registered: np.ndarray
    """(V,) bool: the image was registered (enough tie points to refine its pose)."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per stage: features, matching, triangulation, bundle_adjustment, dense."""
    stats: dict = field(default_factory=dict)
    """Counts and residuals of the stages (pairs, matches, alignment residual, ...)."""

    @property
    def num_registered(self) -> int:
        return int(np.count_nonzero(self.registered))

    def evaluated_points(self, extent=None) -> np.ndarray:
        """The cloud the reconstruction is judged by (labels, Inter proxies, planner scores),
        cut to ``extent`` (map xmin, ymin, xmax, ymax) when given: the dense cloud, unless it
        holds no more points there than the tie points. A dense stage that fused fewer
        points than the sparse one failed (a 20-view flight fused 10 from 44,588 raw ones
        against 1,975 tie points, README "Format 5"), and the tie points describe the scene
        better. The counts are compared inside the extent: the dense cloud is searched only
        there, while tie points reach far beyond (downtown_1's pre-flight: 9,441 dense points
        against 16,236 tie points, of which 1,114 lie inside)."""
        dense, sparse = self.dense_points, self.sparse_points
        if extent is not None:
            dense, sparse = dense[inside_extent(dense, extent)], sparse[inside_extent(sparse, extent)]
        return dense if len(dense) > len(sparse) else sparse


# ------------------------------------------------------------------------------------------------
# Geometry helpers
# ------------------------------------------------------------------------------------------------
def similarity_from_points(src: np.ndarray, tgt: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (scale, rotation, translation) with tgt ~ s R src + t (Umeyama).

    Needs 3 non-collinear point pairs; used to georeference a model by its camera centres.
    """
    src = np.asarray(src, dtype=float).reshape(-1, 3)
    tgt = np.asarray(tgt, dtype=float).reshape(-1, 3)
    if len(src) != len(tgt) or len(src) < 3:
        raise ValueError(f"need >= 3 matching point pairs, got {len(src)} and {len(tgt)}")
    mu_s, mu_t = src.mean(axis=0), tgt.mean(axis=0)
    a, b = src - mu_s, tgt - mu_t
    var_s = np.mean(np.sum(a * a, axis=1))
    if var_s < 1e-12:
        raise ValueError("source points coincide: the similarity is undefined")
    u, sing, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    if sing[1] < 1e-9 * max(sing[0], 1e-300):
        raise ValueError("points are collinear: the rotation about their line is undefined")
    rotation = u @ np.diag(d) @ vt
    scale = float(np.sum(sing * d) / var_s)
    translation = mu_t - scale * rotation @ mu_s
    return scale, rotation, translation


def robust_similarity(src: np.ndarray, tgt: np.ndarray, outlier_factor: float = 3.0
                      ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`similarity_from_points`, refit once without pairs whose residual exceeds
    ``outlier_factor`` x the median; also returns the inlier mask."""
    src, tgt = np.asarray(src, float), np.asarray(tgt, float)
    inliers = np.ones(len(src), dtype=bool)
    scale, rotation, translation = similarity_from_points(src, tgt)
    if outlier_factor > 0 and len(src) > 4:
        residual = np.linalg.norm(tgt - (scale * src @ rotation.T + translation), axis=1)
        keep = residual <= outlier_factor * max(np.median(residual), 1e-9)
        if 3 <= keep.sum() < len(src):
            inliers = keep
            scale, rotation, translation = similarity_from_points(src[keep], tgt[keep])
    return scale, rotation, translation, inliers


def look_at_points(views: ViewSet, config: ReconstructionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where each optical axis meets the ground plane (the frustum-centre point), and the
    look-at distance; near-horizontal views get ``default_depth_m``."""
    axes = views.optical_axes
    down = -axes[:, 2]
    height = views.positions[:, 2] - config.ground_z
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(down > 0.05, height / down, config.default_depth_m)
    depth = np.clip(np.where(np.isfinite(depth) & (depth > 0), depth, config.default_depth_m),
                    1.0, config.max_depth_m)
    return views.positions + axes * depth[:, None], depth


def select_pairs(views: ViewSet, config: ReconstructionConfig | None = None) -> list[tuple[int, int]]:
    """Co-visible image pairs from the poses alone, by the distance of their frustum-centre
    points in footprint radii: per image the ``pair_max_partners`` nearest with optical axes
    within ``pair_max_angle_deg`` (closer than ``pair_max_centre_distance``), and the
    ``pair_wide_partners`` nearest with axes further apart (closer than
    ``pair_wide_max_centre_distance``), which link groups of similar views such as facade
    and nadir ones. Sorted (i < j) pairs, no duplicates."""
    config = config or ReconstructionConfig()
    n = len(views)
    if n < 2:
        return []
    centres, depth = look_at_points(views, config)
    radius = depth * math.tan(views.camera.half_diagonal_fov)
    distance = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=2)
    relative = distance / (0.5 * (radius[:, None] + radius[None, :]))
    np.fill_diagonal(relative, np.inf)
    axes = views.optical_axes
    close_axes = np.clip(axes @ axes.T, -1.0, 1.0) > math.cos(math.radians(config.pair_max_angle_deg))
    tiers = ((close_axes & (relative < config.pair_max_centre_distance), config.pair_max_partners),
             (~close_axes & (relative < config.pair_wide_max_centre_distance), config.pair_wide_partners))
    pairs = set()
    for ok, partners in tiers:
        for i in range(n):
            candidates = np.nonzero(ok[i])[0]
            for j in candidates[np.argsort(relative[i, candidates], kind="stable")][:partners]:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def detect_sky(image: np.ndarray, config: ReconstructionConfig | None = None) -> np.ndarray:
    """Sky pixels (True): bright, textureless regions that reach the top edge of the image.

    SGBM invents disparities on the textureless sky, which explode the error tails. Requiring
    contact with the top edge (a roll-free gimbal keeps the sky up) spares bright, smooth
    ground far away, which looks the same locally.
    """
    config = config or ReconstructionConfig()
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    grey = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), 1.5)
    mean = cv2.blur(grey, (9, 9))
    std = np.sqrt(np.clip(cv2.blur(grey * grey, (9, 9)) - mean * mean, 0.0, None))
    candidate = (mean > config.sky_min_brightness) & (std < config.sky_max_texture)
    candidate = cv2.morphologyEx(candidate.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    _, labels = cv2.connectedComponents(candidate, connectivity=4)
    top = np.unique(labels[:3][candidate[:3] > 0])
    sky = np.isin(labels, top[top > 0]).astype(np.uint8)
    return cv2.dilate(sky, np.ones((5, 5), np.uint8)).astype(bool)


# ------------------------------------------------------------------------------------------------
# The chain
# ------------------------------------------------------------------------------------------------
class _Timer:
    """Accumulates wall time per stage name."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start


@contextlib.contextmanager
def _colmap_logging(verbose: bool):
    """COLMAP logs every image at INFO; keep the console quiet unless asked."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _validate(images: list[Path], recorded: ViewSet, sky_masks) -> list[Path]:
    images = [Path(p) for p in images]
    if len(images) < 2:
        raise ValueError(f"need at least 2 images, got {len(images)}")
    if len(images) != len(recorded):
        raise ValueError(f"{len(images)} images but {len(recorded)} recorded poses")
    missing = [str(p) for p in images if not p.is_file()]
    if missing:
        raise ValueError(f"missing image files: {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    if not (np.all(np.isfinite(recorded.positions)) and np.all(np.isfinite(recorded.rotations))):
        raise ValueError("recorded poses must be finite")
    if sky_masks is not None:
        if len(sky_masks) != len(images):
            raise ValueError(f"{len(sky_masks)} sky masks for {len(images)} images")
        shape = (recorded.camera.height, recorded.camera.width)
        bad = [i for i, m in enumerate(sky_masks) if np.shape(m) != shape]
        if bad:
            raise ValueError(f"sky masks {bad[:5]} are not {shape} (height, width)")
    return images


def _stage_images(images: list[Path], workdir: Path) -> tuple[Path, list[str]]:
    """Give every image a unique name in one folder, as COLMAP's reader wants (links, or copies
    where links are not allowed)."""
    folder = workdir / "colmap_images"
    inside = [str(p) for p in images if folder.resolve() in p.resolve().parents]
    if inside:
        raise ValueError(f"input images must not live in the working folder {folder}: {inside[:3]}")
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    names = []
    for i, source in enumerate(images):
        name = f"{i:05d}{source.suffix.lower()}"
        target = folder / name
        try:
            os.symlink(source.resolve(), target)
        except OSError:
            shutil.copyfile(source, target)
        names.append(name)
    return folder, names


def _extract(database: Path, folder: Path, names: list[str], camera: CameraModel,
             config: ReconstructionConfig) -> None:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(repr(float(v)) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = config.num_threads
    extraction.sift.max_num_features = config.max_num_features
    extraction.sift.peak_threshold = config.sift_peak_threshold
    pycolmap.extract_features(database, folder, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)


def _match(database: Path, workdir: Path, names: list[str], pairs: list[tuple[int, int]],
           config: ReconstructionConfig) -> None:
    pair_file = workdir / "pairs.txt"
    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pair_file)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = config.min_num_inliers
    verification.ransac.max_error = config.ransac_max_error_px
    verification.ransac.random_seed = config.seed
    pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)


def _model_with_poses(database: Path, names: list[str], views: ViewSet,
                      ) -> tuple[pycolmap.Reconstruction, dict[int, int]]:
    """An empty COLMAP model holding the database's camera and images at the given poses;
    also maps COLMAP image ids to our indices."""
    index_of_name = {name: i for i, name in enumerate(names)}
    db = pycolmap.Database.open(database)
    try:
        cameras = db.read_all_cameras()
        db_images = db.read_all_images()
    finally:
        db.close()
    if len(cameras) != 1:
        raise RuntimeError(f"expected one camera in the database, found {len(cameras)}")
    camera = cameras[0]
    if (camera.width, camera.height) != (views.camera.width, views.camera.height):
        raise ValueError(f"images are {camera.width}x{camera.height} px but the camera model is "
                         f"{views.camera.width}x{views.camera.height}")
    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(camera)
    index_of_id = {}
    for db_image in db_images:
        i = index_of_name[db_image.name]
        index_of_id[db_image.image_id] = i
        image = pycolmap.Image(name=db_image.name, camera_id=camera.camera_id, image_id=db_image.image_id)
        model.add_image_with_trivial_frame(image, _cam_from_world(views.rotations[i], views.positions[i]))
    return model, index_of_id


def _cam_from_world(rotation: np.ndarray, position: np.ndarray) -> pycolmap.Rigid3d:
    qvec, tvec = pose_to_colmap(rotation, position)
    w, x, y, z = qvec
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([x, y, z, w])), tvec)


def _set_pose(model: pycolmap.Reconstruction, image_id: int, rotation, position) -> None:
    model.frame(model.image(image_id).frame_id).rig_from_world = _cam_from_world(rotation, position)


def _triangulation_options(config: ReconstructionConfig, tolerance: float = 1.0
                           ) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's triangulation settings; ``tolerance`` scales its reprojection and angle limits
    (the first round triangulates at the recorded, noisy poses)."""
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    options.mapper.filter_max_reproj_error = config.max_reprojection_error_px * tolerance
    options.mapper.filter_min_tri_angle = config.min_triangulation_angle_deg
    options.triangulation.min_angle = config.min_triangulation_angle_deg
    for name in ("create_max_angle_error", "continue_max_angle_error", "merge_max_reproj_error",
                 "complete_max_reproj_error"):
        setattr(options.triangulation, name, getattr(options.triangulation, name) * tolerance)
    options.triangulation.random_seed = config.seed
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    return options


def _bundle_adjust(model: pycolmap.Reconstruction, image_ids: list[int], config: ReconstructionConfig,
                   priors: np.ndarray | None = None) -> None:
    """Poses and points free, intrinsics fixed (a calibrated survey camera). With ``priors``
    (recorded centres per image id, map frame) and ``position_prior_sigma_m``, the centres
    are tied to them; otherwise the gauge is held by two cameras and the similarity fit
    moves the whole model afterwards."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = config.ba_loss_scale_px
    options.ceres.solver_options.max_num_iterations = config.ba_max_iterations
    options.ceres.solver_options.function_tolerance = config.ba_function_tolerance
    options.ceres.solver_options.num_threads = config.num_threads
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in image_ids:
        ba_config.add_image(image_id)
    if priors is not None and config.position_prior_sigma_m is not None and len(image_ids) >= 3 \
            and not _collinear(np.array([priors[i] for i in image_ids]), config):
        horizontal, vertical = (max(float(v), config.position_prior_min_sigma_m)
                                for v in config.position_prior_sigma_m)
        covariance = np.diag([horizontal**2, horizontal**2, vertical**2])
        pose_priors = []
        for image_id in image_ids:
            prior = pycolmap.PosePrior()
            prior.position = np.asarray(priors[image_id], dtype=float)
            prior.position_covariance = covariance
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            prior.corr_data_id = model.image(image_id).data_id
            pose_priors.append(prior)
        prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
        prior_options.alignment_ransac.random_seed = config.seed
        adjuster = pycolmap.create_pose_prior_bundle_adjuster(options, prior_options, ba_config, pose_priors,
                                                              model)
    else:
        if len(image_ids) >= 2:
            ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        adjuster = pycolmap.create_default_bundle_adjuster(options, ba_config, model)
    adjuster.solve()
    model.update_point_3d_errors()  # the adjuster leaves the triangulation-time errors behind


def _collinear(positions: np.ndarray, config: ReconstructionConfig) -> bool:
    """Centres along one line (a single strip): they leave the roll about it undetermined."""
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(np.asarray(positions).T)), 0.0))  # ascending
    return bool(spread[1] < config.alignment_min_spread_ratio * spread[2])


def _filter_points(model: pycolmap.Reconstruction, config: ReconstructionConfig) -> int:
    """Drop points the adjustment left with large errors or too few views; returns how many."""
    bad = [pid for pid, p in model.points3D.items()
           if p.error > config.max_reprojection_error_px or p.track.length() < 2]
    for pid in bad:
        model.delete_point3D(pid)
    return len(bad)


def _registered_ids(model: pycolmap.Reconstruction, config: ReconstructionConfig) -> list[int]:
    return sorted(i for i, image in model.images.items()
                  if image.num_points3D >= config.min_observations_per_image)


def _align(model: pycolmap.Reconstruction, image_ids: list[int], index_of_id: dict[int, int],
           recorded: ViewSet, config: ReconstructionConfig) -> dict:
    """Georeference: move the model so its refined camera centres fit the recorded ones.

    Centres along one line (a single strip) leave the roll about it to GNSS noise; then
    points ahead of each camera on its optical axis join the fit, which brings in the
    recorded attitude (INS) as a real pipeline's orientation priors would.
    """
    src = np.array([model.image(i).projection_center() for i in image_ids])
    index = [index_of_id[i] for i in image_ids]
    tgt = recorded.positions[index]
    collinear = _collinear(tgt, config)
    if collinear:
        depth = float(np.median(look_at_points(recorded.subset(index), config)[1]))
        model_scale = np.sqrt(np.sum(np.var(src, axis=0)) / max(np.sum(np.var(tgt, axis=0)), 1e-12))
        model_axes = np.array([model.image(i).cam_from_world().rotation.matrix()[2] for i in image_ids])
        src = np.concatenate([src, src + model_axes * depth * model_scale])
        tgt = np.concatenate([tgt, tgt + recorded.optical_axes[index] * depth])
    try:
        scale, rotation, translation, inliers = robust_similarity(src, tgt, config.alignment_outlier_factor)
    except ValueError:  # all centres at one spot or on a line with no attitude help: keep the model
        return {"alignment_failed": True}
    inliers = inliers[:len(image_ids)]
    tgt = tgt[:len(image_ids)]
    model.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rotation), translation))
    moved = np.array([model.image(i).projection_center() for i in image_ids])
    residual = np.linalg.norm(moved - tgt, axis=1)
    return {"alignment_scale": scale, "alignment_rms_m": float(np.sqrt(np.mean(residual[inliers] ** 2))),
            "alignment_outliers": int(np.count_nonzero(~inliers)), "alignment_used_attitude": bool(collinear)}


def reconstruct(images: list[Path], recorded: ViewSet, workdir: Path,
                config: ReconstructionConfig | None = None,
                sky_masks: list[np.ndarray] | None = None, progress: bool = False,
                dense_extent: tuple[float, float, float, float] | None = None,
                height_range: tuple[float, float] | None = None) -> Reconstruction:
    """Sparse (and dense) reconstruction of ``images`` taken at the ``recorded`` poses.

    ``recorded`` carries the log's poses (noisy like GNSS/INS) and the calibrated camera; the
    images are what the camera saw at the true poses. ``sky_masks`` (H x W bool, True = sky)
    keep dense stereo off the sky; without them bright textureless pixels are detected.
    ``dense_extent`` (map xmin, ymin, xmax, ymax) drops each pair's dense points outside it
    before fusion: oblique views see the ground far beyond the area of interest (a 350-image
    flight of a 100 m block fused 33 M points, most of them outside it).
    ``height_range`` (map z low, high), e.g. from a proxy, bounds the dense search; without it
    the tie points' heights do (``scene_height_percentiles``).
    Working files (``database.db``, ``colmap_images/`` links, ``pairs.txt``) go to ``workdir``
    and are overwritten.
    """
    config = config or ReconstructionConfig()
    images = _validate(images, recorded, sky_masks)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    database = workdir / "database.db"
    for stale in (database, workdir / "database.db-wal", workdir / "database.db-shm"):
        stale.unlink(missing_ok=True)
    timer = _Timer()
    stats: dict = {"images": len(images)}
    bar = tqdm(total=5, desc="reconstruct", disable=not progress)
    pycolmap.set_random_seed(config.seed)

    with _colmap_logging(config.verbose):
        bar.set_postfix_str("features")
        with timer("features"):
            folder, names = _stage_images(images, workdir)
            _extract(database, folder, names, recorded.camera, config)
        bar.update()

        bar.set_postfix_str("matching")
        with timer("matching"):
            pairs = select_pairs(recorded, config)
            stats["pairs_selected"] = len(pairs)
            if pairs:
                _match(database, workdir, names, pairs, config)
            db = pycolmap.Database.open(database)
            try:
                stats["keypoints_mean"] = float(np.mean([db.num_keypoints_for_image(i.image_id)
                                                         for i in db.read_all_images()]))
                stats["pairs_verified"] = int(db.num_verified_image_pairs())
                stats["inlier_matches"] = int(db.num_inlier_matches())
            finally:
                db.close()
            model, index_of_id = _model_with_poses(database, names, recorded)
        bar.update()

        if config.pose_estimation == "mapper":
            with timer("mapping"):
                model, mapper_stats = _map_poses(database, folder, workdir, index_of_id, recorded, config)
            stats.update(mapper_stats)
        elif config.pose_estimation != "recorded":
            raise ValueError("pose_estimation must be 'mapper' or 'recorded', "
                             f"got {config.pose_estimation!r}")
        initial = _triangulation_options(config, config.initial_pose_tolerance)
        options = _triangulation_options(config)
        registered_ids: list[int] = []
        for round_index in range(max(1, config.refinement_rounds) if len(model.images) >= 3 else 0):
            with timer("triangulation"):
                first = round_index == 0 and config.pose_estimation == "recorded"
                model = pycolmap.triangulate_points(model, database, folder, workdir / "sparse",
                                                    clear_points=True,
                                                    options=initial if first else options)
                registered_ids = _registered_ids(model, config)
                for image_id in set(model.images) - set(registered_ids):  # back to the log's pose
                    i = index_of_id[image_id]
                    _set_pose(model, image_id, recorded.rotations[i], recorded.positions[i])
            if len(registered_ids) < 3:
                break
            with timer("bundle_adjustment"):
                _bundle_adjust(model, registered_ids, config,
                               {i: recorded.positions[index_of_id[i]] for i in registered_ids})
                stats["points_filtered"] = _filter_points(model, config)
                stats.update(_align(model, registered_ids, index_of_id, recorded, config))
        bar.update(2)

    refined = _views_of(model, index_of_id, recorded, registered_ids)
    registered = np.zeros(len(images), dtype=bool)
    registered[[index_of_id[i] for i in registered_ids]] = True
    points = list(model.points3D.values())
    sparse = np.array([p.xyz for p in points]).reshape(-1, 3)
    track = np.array([p.track.length() for p in points], dtype=int)
    error = np.array([p.error for p in points], dtype=float)
    stats.update(sparse_points=len(points), registered=int(registered.sum()),
                 mean_track_length=float(track.mean()) if len(track) else 0.0,
                 mean_reprojection_error_px=float(error.mean()) if len(error) else float("nan"))

    dense = np.zeros((0, 3))
    if config.dense and registered.sum() >= 2:
        bar.set_postfix_str("dense")
        if height_range is None:
            height_range = tie_point_height_range(sparse, config.scene_height_rank, track,
                                                  config.scene_height_min_track)
        stats["dense_height_range_m"] = height_range
        with timer("dense"):
            dense, dense_stats = _dense(images, model, index_of_id, refined, registered_ids, config,
                                        sky_masks, progress, dense_extent, height_range)
        stats.update(dense_stats)
    stats["dense_points"] = len(dense)
    bar.update()
    bar.close()
    for stage in ("features", "matching", "mapping", "triangulation", "bundle_adjustment", "dense"):
        timer.seconds.setdefault(stage, 0.0)
    return Reconstruction(sparse, track, error, dense, refined, registered, timer.seconds, stats)


def tie_point_height_range(points: np.ndarray, rank: int, track: np.ndarray | None = None,
                           min_track: int = 1) -> tuple[float, float] | None:
    """(n-th lowest, n-th highest) height of the tie points seen in ``min_track`` images or
    more (``track``: each point's track length; all points when fewer than 2 * rank are);
    None with fewer than 2 * rank points. All tie points count, not only those in the dense
    extent, so cropping the dense cloud does not change what each pair searches."""
    points = np.asarray(points, float).reshape(-1, 3)
    if track is not None:
        long_tracks = points[np.asarray(track) >= min_track]
        if len(long_tracks) >= 2 * rank:
            points = long_tracks
    if len(points) < 2 * rank:
        return None
    z = np.sort(points[:, 2])
    return float(z[rank - 1]), float(z[-rank])


def _map_poses(database: Path, folder: Path, workdir: Path, index_of_id: dict[int, int],
               recorded: ViewSet, config: ReconstructionConfig
               ) -> tuple[pycolmap.Reconstruction, dict]:
    """Poses from the matches alone (COLMAP's incremental mapper; the largest model), then
    georeferenced by a similarity fit of its centres to the recorded ones. Images outside the
    model did not register: they are left out, as in a real flight. A largest model under
    ``mapper_min_model_share`` of the images is mapped again with the next seed, up to
    ``mapper_attempts`` runs; after the last, an empty model (the flight failed)."""
    needed = max(3, config.mapper_min_model_share * len(index_of_id))
    for attempt in range(max(1, config.mapper_attempts)):
        options = _triangulation_options(config)
        options.multiple_models = True
        if attempt:  # the first run is seeded as before the retries existed
            options.random_seed = config.seed + attempt
            pycolmap.set_random_seed(config.seed + attempt)
        shutil.rmtree(workdir / "mapper", ignore_errors=True)
        models = pycolmap.incremental_mapping(database, folder, workdir / "mapper", options)
        largest = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
        registered = largest.num_reg_images() if largest is not None else 0
        if registered >= needed:
            break
    stats = {"mapper_models": len(models), "mapper_registered": registered,
             "mapper_attempts": attempt + 1}
    if largest is None or registered < needed:
        stats["mapper_failed"] = True
        return pycolmap.Reconstruction(), stats
    image_ids = sorted(largest.reg_image_ids())
    alignment = _align(largest, image_ids, index_of_id, recorded, config)
    stats.update({f"mapper_{k}": v for k, v in alignment.items()})
    return largest, stats


def _views_of(model: pycolmap.Reconstruction, index_of_id: dict[int, int], recorded: ViewSet,
              registered_ids: list[int]) -> ViewSet:
    positions, rotations = recorded.positions.copy(), recorded.rotations.copy()
    for image_id in registered_ids:
        image = model.image(image_id)
        i = index_of_id[image_id]
        rotations[i] = image.cam_from_world().rotation.matrix().T
        positions[i] = image.projection_center()
    return ViewSet(positions, rotations, recorded.camera)


# ------------------------------------------------------------------------------------------------
# Dense stereo
# ------------------------------------------------------------------------------------------------
def _observed_points(model: pycolmap.Reconstruction, image_id: int) -> set[int]:
    return {p.point3D_id for p in model.image(image_id).points2D if p.has_point3D()}


def _dense_pairs(model: pycolmap.Reconstruction, index_of_id: dict[int, int], views: ViewSet,
                 registered_ids: list[int], config: ReconstructionConfig
                 ) -> list[tuple[int, int, np.ndarray]]:
    """Stereo pairs among the registered images: enough shared tie points, a triangulation
    angle SGBM handles, similar viewing directions, no epipole inside the image. Returns
    (index i, index j, shared tie points (K, 3))."""
    observed = {i: _observed_points(model, i) for i in registered_ids}
    xyz = {pid: p.xyz for pid, p in model.points3D.items()}
    axes = views.optical_axes
    candidates: dict[int, list[tuple[float, int]]] = {i: [] for i in registered_ids}
    shared_points: dict[tuple[int, int], np.ndarray] = {}
    cos_axis = math.cos(math.radians(config.dense_max_axis_angle_deg))
    for a_pos, a in enumerate(registered_ids):
        for b in registered_ids[a_pos + 1:]:
            common = observed[a] & observed[b]
            if len(common) < config.dense_min_common_points:
                continue
            i, j = index_of_id[a], index_of_id[b]
            if axes[i] @ axes[j] < cos_axis or _epipole_inside(views, i, j) or _epipole_inside(views, j, i):
                continue
            pts = np.array([xyz[p] for p in common])
            ray_i = pts - views.positions[i]
            ray_j = pts - views.positions[j]
            cos_tri = np.einsum("ij,ij->i", ray_i, ray_j) / (
                np.linalg.norm(ray_i, axis=1) * np.linalg.norm(ray_j, axis=1))
            angle = math.degrees(math.acos(float(np.clip(np.median(cos_tri), -1.0, 1.0))))
            if not config.dense_min_angle_deg <= angle <= config.dense_max_angle_deg:
                continue
            key = (min(i, j), max(i, j))
            shared_points[key] = pts
            ideal = config.dense_ideal_angle_deg
            score = len(common) * min(angle / ideal, ideal / max(angle, 1e-9))
            candidates[a].append((score, b))
            candidates[b].append((score, a))
    chosen = set()
    for a, options in candidates.items():
        for _, b in sorted(options, reverse=True)[:config.dense_partners]:
            i, j = index_of_id[a], index_of_id[b]
            chosen.add((min(i, j), max(i, j)))
    return [(i, j, shared_points[(i, j)]) for i, j in sorted(chosen)]


def _epipole_inside(views: ViewSet, i: int, j: int, margin: float = 0.25) -> bool:
    """Camera j projects into image i (enlarged by ``margin``): rectification degenerates."""
    cam = views.camera
    local = views.rotations[i].T @ (views.positions[j] - views.positions[i])
    if abs(local[2]) < 1e-9:
        return False
    u = cam.fx * local[0] / local[2] + cam.cx
    v = cam.fy * local[1] / local[2] + cam.cy
    return (-margin * cam.width <= u <= (1 + margin) * cam.width
            and -margin * cam.height <= v <= (1 + margin) * cam.height)


def _opencv_intrinsics(camera: CameraModel) -> np.ndarray:
    """COLMAP puts the top-left pixel's centre at (0.5, 0.5), OpenCV at (0, 0)."""
    return np.array([[camera.fx, 0.0, camera.cx - 0.5], [0.0, camera.fy, camera.cy - 0.5], [0.0, 0.0, 1.0]])


def inside_extent(points: np.ndarray, extent) -> np.ndarray:
    """Mask of points whose x, y lie in the map-frame (xmin, ymin, xmax, ymax)."""
    xmin, ymin, xmax, ymax = extent
    return ((points[:, 0] >= xmin) & (points[:, 0] <= xmax)
            & (points[:, 1] >= ymin) & (points[:, 1] <= ymax))


def _dense(images: list[Path], model, index_of_id, views: ViewSet, registered_ids, config,
           sky_masks, progress: bool, extent, height_range=None) -> tuple[np.ndarray, dict]:
    pairs = _dense_pairs(model, index_of_id, views, registered_ids, config)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def load(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in cache:
            bgr = cv2.imread(str(images[i]), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot read image {images[i]}")
            grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            sky = np.asarray(sky_masks[i], bool) if sky_masks is not None else detect_sky(grey, config)
            cache[i] = (grey, sky)
        return cache[i]

    clouds, pair_ids = [], []
    for k, (i, j, shared) in enumerate(tqdm(pairs, desc="dense pairs", disable=not progress)):
        points = stereo_pair(views, i, j, shared, load(i), load(j), config, height_range)
        if extent is not None:
            points = points[inside_extent(points, extent)]
        if len(points):
            clouds.append(points)
            pair_ids.append(np.full(len(points), k, dtype=np.int32))
    if not clouds:
        return np.zeros((0, 3)), {"dense_pairs": len(pairs), "dense_raw_points": 0}
    raw = np.concatenate(clouds)
    fused = fuse_points(raw, np.concatenate(pair_ids), config)
    return fused, {"dense_pairs": len(pairs), "dense_raw_points": len(raw)}


def stereo_pair(views: ViewSet, i: int, j: int, shared: np.ndarray, left, right,
                config: ReconstructionConfig, height_range: tuple[float, float] | None = None
                ) -> np.ndarray:
    """Rectify the pair with its refined relative pose, run SGBM in the range
    :func:`disparity_search` sets from the shared tie points (K, 3) and those points moved to
    the low and high end of ``height_range`` (what the scene can hold above and below them),
    refine the disparities to sub-pixel, and return the valid pixels as map points. ``left``
    and ``right`` are (grey image, sky mask) of views i and j."""
    cam = views.camera
    size = (cam.width, cam.height)
    k = _opencv_intrinsics(cam)
    rot_i, rot_j = views.rotations[i], views.rotations[j]
    relative = rot_j.T @ rot_i  # camera i -> camera j
    translation = (rot_j.T @ (views.positions[i] - views.positions[j])).reshape(3, 1)
    # flags=0: the principal points may differ, which keeps converging pairs' disparities small
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(k, np.zeros(5), k, np.zeros(5), size, relative, translation,
                                                flags=0, alpha=config.rectify_alpha)
    vertical = abs(p2[1, 3]) > abs(p2[0, 3])
    axis = 1 if vertical else 0

    def disparities(local: np.ndarray) -> np.ndarray:
        """Rectified disparities of points in camera i's frame (OpenCV's P2 takes points in
        rectified camera-1 coordinates)."""
        return _project(p1, local @ r1.T)[:, axis] - _project(p2, local @ r1.T)[:, axis]

    local_i = (shared - views.positions[i]) @ rot_i
    tie_disparities, lifted_disparities = disparities(local_i), np.zeros(0)
    if height_range is not None:
        lifted = np.concatenate([np.column_stack([shared[:, :2], np.full(len(shared), z)])
                                 for z in height_range])
        local = (lifted - views.positions[i]) @ rot_i
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * local[:, 0] / local[:, 2] + cam.cx
            v = cam.fy * local[:, 1] / local[:, 2] + cam.cy
        # moved points behind or far outside view i say nothing about this pair
        seen = ((local[:, 2] > 1.0) & (np.abs(u - cam.cx) < 0.6 * cam.width)
                & (np.abs(v - cam.cy) < 0.6 * cam.height))
        lifted_disparities = disparities(local[seen])
        local_i = np.concatenate([local_i, local[seen]])
    min_disp, num_disp = disparity_search(tie_disparities, lifted_disparities, config)
    row_length = cam.height if vertical else cam.width
    if num_disp > 0.7 * row_length:
        return np.zeros((0, 3))  # a search nearly as wide as the rows matches little but noise

    grey_i, sky_i = left
    grey_j, _ = right
    maps_i = cv2.initUndistortRectifyMap(k, np.zeros(5), r1, p1, size, cv2.CV_32FC1)
    maps_j = cv2.initUndistortRectifyMap(k, np.zeros(5), r2, p2, size, cv2.CV_32FC1)
    rect_i = cv2.remap(grey_i, *maps_i, cv2.INTER_LINEAR)
    rect_j = cv2.remap(grey_j, *maps_j, cv2.INTER_LINEAR)
    inside = cv2.remap(np.full(grey_i.shape, 255, np.uint8), *maps_i, cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    sky = cv2.remap(sky_i.astype(np.uint8), *maps_i, cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=1) > 0
    if vertical:  # SGBM searches along rows: make the vertical epipolar lines rows
        rect_i, rect_j = np.ascontiguousarray(rect_i.T), np.ascontiguousarray(rect_j.T)
        inside_rows = inside.T
    else:
        inside_rows = inside
    # SGBM leaves the first minDisparity + numDisparities columns of a row unmatched (their
    # candidates would fall off the right image), and a converging pair's disparities start
    # far from 0 (flags=0 above). So the right image moves by min_disp, the search then
    # starts at 0, and both are padded by its width: SGBM's unmatched border falls on the
    # padding, in either matching direction (README, "Format 6").
    shift, pad = min_disp, num_disp
    rect_i = _pad_columns(rect_i, pad)
    rect_j = _pad_columns(_shift_columns(rect_j, shift), pad)
    block = config.sgbm_block_size
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disp, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=-1,
                                 uniquenessRatio=config.sgbm_uniqueness_ratio,
                                 speckleWindowSize=config.sgbm_speckle_window,
                                 speckleRange=config.sgbm_speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(rect_i, rect_j).astype(np.float32) / 16.0
    if config.lr_max_diff_px >= 0:
        disp = left_right_check(disp, _right_disparity(sgbm, rect_i, rect_j), config.lr_max_diff_px,
                                invalid=-1.0)
    if config.subpixel_window > 0:
        matched = (disp > 0) & (disp < num_disp - 1) & _pad_columns(inside_rows, pad)
        disp = refine_disparity(disp, rect_i, rect_j, matched, config.subpixel_window,
                                config.subpixel_iterations)
    disp = disp[:, pad:pad + inside_rows.shape[1]] + shift  # the images' own columns and disparities
    if vertical:
        disp = np.ascontiguousarray(disp.T)
    valid = (disp > min_disp) & (disp < min_disp + num_disp - 1) & inside & ~sky
    if not valid.any():
        return np.zeros((0, 3))
    xyz_rect = cv2.reprojectImageTo3D(disp, q)[valid].astype(np.float64)
    # Rectified frame of camera i -> camera i -> map.
    points = (xyz_rect @ r1) @ rot_i.T + views.positions[i]
    depth = (points - views.positions[i]) @ rot_i[:, 2]
    shared_depth = local_i[:, 2]
    keep = np.isfinite(points).all(axis=1) & (depth > 0.5 * shared_depth.min()) & (
        depth < 2.0 * shared_depth.max())
    return points[keep]


def disparity_search(tie: np.ndarray, lifted: np.ndarray, config: ReconstructionConfig
                     ) -> tuple[int, int]:
    """(minDisparity, numDisparities) of a pair from the disparities of its shared tie points
    and of those points moved to the scene's lowest and highest heights: their 2-98 %
    range, widened by the margin and 15 %. A range wider than ``max_num_disparities`` is
    cut around the tie points' own (widened alike), which it keeps whole where it can, and
    the rest of the cap goes to each side in proportion to what it lacks. The tie points mark
    where the pair's surfaces are; moved heights bound what they miss (roofs on a nadir
    flight). On oblique pairs the moved points span far more than the cap (the
    downtown_0 70 % oblique grid: 373 px needed in the median pair, 85 % of its pairs over
    256), and a cut that kept the low end lost the nearest surfaces."""
    def widened(values: np.ndarray) -> tuple[float, float]:
        low, high = np.percentile(values, [2, 98])
        spread = high - low
        return (low - config.disparity_margin_px - 0.15 * spread,
                high + config.disparity_margin_px + 0.15 * spread)

    cap = config.max_num_disparities
    low, high = widened(np.concatenate([tie, lifted]))
    if high - low > cap and len(tie):
        tie_low, tie_high = widened(tie)
        lacks_low, lacks_high = max(0.0, tie_low - low), max(0.0, high - tie_high)
        spare = max(0.0, cap - (tie_high - tie_low))
        share = lacks_low / (lacks_low + lacks_high) if lacks_low + lacks_high > 0 else 0.5
        low, high = tie_low - spare * share, tie_high + spare * (1.0 - share)
    min_disp = int(math.floor(low))
    return min_disp, int(min(cap, 16 * math.ceil(max(high - min_disp, 16) / 16)))


def _shift_columns(image: np.ndarray, shift: int) -> np.ndarray:
    """``image`` moved ``shift`` columns right (left when negative), zeros where it left."""
    moved = np.zeros_like(image)
    width = image.shape[1]
    if abs(shift) < width:
        if shift >= 0:
            moved[:, shift:] = image[:, :width - shift]
        else:
            moved[:, :width + shift] = image[:, -shift:]
    return moved


def _pad_columns(image: np.ndarray, pad: int) -> np.ndarray:
    """``pad`` zero columns on both sides."""
    return np.pad(image, ((0, 0), (pad, pad)))


def _right_disparity(sgbm, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Disparity of the right image (left x = right x + d) from the same matcher on mirrored
    images: mirrored, the right image becomes the left one with the same disparity range."""
    flipped = sgbm.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
    return np.ascontiguousarray(flipped[:, ::-1]).astype(np.float32) / 16.0


def refine_disparity(disp: np.ndarray, left: np.ndarray, right: np.ndarray, valid: np.ndarray,
                     window: int = 13, iterations: int = 2, max_step_px: float = 1.0) -> np.ndarray:
    """Sub-pixel disparities (left x matches right x - d) by Gauss-Newton on the photometric
    error over ``window`` x ``window`` windows, started from ``disp`` (SGBM's).

    Each step warps the right image by the window-smoothed disparity (within a window the
    warp is then close to the window's own, even on slanted surfaces; warping every pixel by
    its own pixel-locked value would keep the locking), and solves for the window's shift
    with the mean of both images' gradients (second-order accurate). A global gain absorbs
    exposure differences. Pixels near depth edges (own disparity more than 1 px from the
    window's mean), with too few valid neighbours or without texture, and steps beyond
    ``max_step_px`` keep the input. Invalid pixels (``valid`` False) are returned unchanged.
    """
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be odd and >= 3, got {window}")
    height, width = disp.shape
    left = left.astype(np.float32)
    right = right.astype(np.float32)
    xs = np.broadcast_to(np.arange(width, dtype=np.float32), (height, width))
    kernel = np.array([[-0.5, 0.0, 0.5]], np.float32)
    grad_left = cv2.filter2D(left, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE)
    grad_right = cv2.filter2D(right, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE)

    def box(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_32F, (window, window), normalize=False,
                             borderType=cv2.BORDER_CONSTANT)

    disp = np.asarray(disp, np.float32)
    valid = np.asarray(valid, bool) & np.isfinite(disp)
    start = np.where(valid, disp, 0.0).astype(np.float32)
    weight = valid.astype(np.float32)
    count = box(weight)
    base = box(start * weight) / np.maximum(count, 1e-6)
    usable = valid & (np.abs(start - base) <= 1.0) & (count >= 0.5 * window * window)
    gain = None
    refined = start
    for step in range(max(1, iterations)):
        if step:
            w = usable.astype(np.float32)
            base = np.where(usable, box(refined * w) / np.maximum(box(w), 1e-6), base)
        x_right = xs - base
        rows_inside = ((x_right >= 0) & (x_right <= width - 1)).astype(np.float32)
        warped, warped_grad = _sample_rows(right, x_right), _sample_rows(grad_right, x_right)
        w = usable.astype(np.float32) * rows_inside
        if gain is None:
            gain = float(np.sum(left * w) / max(float(np.sum(warped * w)), 1e-6))
        error = left - gain * warped
        grad = 0.5 * (grad_left + gain * warped_grad)
        energy = box(grad * grad * w)
        delta = -box(error * grad * w) / np.maximum(energy, 1e-6)
        usable &= (energy > 1e-3 * window * window) & (np.abs(delta) <= max_step_px)
        refined = base + np.clip(delta, -max_step_px, max_step_px)
    usable &= np.abs(refined - start) <= max_step_px
    return np.where(usable, refined, disp).astype(np.float32)


def _sample_rows(image: np.ndarray, x: np.ndarray) -> np.ndarray:
    """image[row, x] by linear interpolation along each row, x clamped to the row. (cv2.remap
    rounds coordinates to 1/32 px: on a surface at constant disparity that is a bias of up
    to 1/64 px.)"""
    width = image.shape[1]
    x = np.clip(x, 0.0, width - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 2)
    frac = (x - x0).astype(np.float32)
    left = np.take_along_axis(image, x0, axis=1)
    return left + frac * (np.take_along_axis(image, x0 + 1, axis=1) - left)


def left_right_check(disp_left: np.ndarray, disp_right: np.ndarray, max_diff: float,
                     invalid: float = -1.0) -> np.ndarray:
    """Keep left disparities the right image confirms: pixel x matches x - d in the right
    image, whose own disparity must agree within ``max_diff``. Occlusions and mismatches
    fail the test; the rest is set to ``invalid``."""
    height, width = disp_left.shape
    x_right = np.round(np.arange(width)[None, :] - disp_left).astype(np.int64)
    inside = (x_right >= 0) & (x_right < width) & np.isfinite(disp_left)
    rows = np.broadcast_to(np.arange(height)[:, None], disp_left.shape)
    back = np.full(disp_left.shape, np.inf, dtype=np.float32)
    back[inside] = disp_right[rows[inside], x_right[inside]]
    out = disp_left.copy()
    out[~(np.abs(back - disp_left) <= max_diff)] = invalid
    return out


def _project(p: np.ndarray, points: np.ndarray) -> np.ndarray:
    h = points @ p[:, :3].T + p[:, 3]
    return h[:, :2] / h[:, 2:3]


def fuse_points(points: np.ndarray, pair_ids: np.ndarray, config: ReconstructionConfig | None = None
                ) -> np.ndarray:
    """Merge per-pair clouds: keep points whose consistency cell holds points of at least
    ``min_pairs_per_point`` pairs, then average them per ``voxel_size_m`` voxel."""
    config = config or ReconstructionConfig()
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    pair_ids = np.asarray(pair_ids)
    if len(points) == 0:
        return points
    if config.min_pairs_per_point > 1:
        cell = np.floor(points / config.consistency_voxel_m).astype(np.int64)
        _, cell_index = np.unique(cell, axis=0, return_inverse=True)
        cell_index = cell_index.ravel()
        distinct = np.unique(np.column_stack([cell_index, pair_ids]), axis=0)
        pairs_per_cell = np.bincount(distinct[:, 0], minlength=cell_index.max() + 1)
        keep = pairs_per_cell[cell_index] >= config.min_pairs_per_point
        points = points[keep]
        if len(points) == 0:
            return points
    voxel = np.floor(points / config.voxel_size_m).astype(np.int64)
    _, index, counts = np.unique(voxel, axis=0, return_inverse=True, return_counts=True)
    index = index.ravel()
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, index, points)
    return sums / counts[:, None]
