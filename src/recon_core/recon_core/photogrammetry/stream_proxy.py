"""A proxy from a stream of pre-flight images and camera poses (the onsite loop, README).

Frames arrive one message at a time, the way a camera driver and a pose source publish them:
images (with their stamp and encoding), the camera's intrinsics, and camera poses in ``map``.
:class:`StreamProxyBuilder` pairs each image with the pose nearest its stamp within a tolerance,
keeps the paired frames on disk, and on :meth:`~StreamProxyBuilder.build` runs the same chain as
the simulation lab's Inter proxy (photogrammetry.reconstruct, then the height field of
photogrammetry.height_field) on the frames so far, so a partial proxy is usable before the
stream ends.

What cannot be used is counted under a named reason and skipped, never raised: an unsupported
encoding or malformed image, an image before any camera intrinsics, a stamp seen before
(duplicate), an image older than the newest paired one by more than ``max_lag_s`` (out of order
beyond what the pose buffer holds), an image whose pose never comes within the tolerance
(the pose stream went ``max_lag_s`` past it).
"""

from __future__ import annotations

import bisect
import dataclasses
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.photogrammetry.height_field import proxy_from_points
from recon_core.photogrammetry.reconstruct import ReconstructionConfig, reconstruct

ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
"""sensor_msgs/Image encodings the builder reads, with their channel counts."""


@dataclass
class StreamProxyConfig:
    """How a stream becomes a proxy."""

    stamp_tolerance_s: float = 0.05
    """Largest gap between an image's stamp and its pose's."""
    max_lag_s: float = 5.0
    """An image waits for its pose until the pose stream is this far past it (in stream
    time), and an image older than the newest paired one by more than this is out of order.
    The images' own stamps do not end the wait: on a loaded machine, or a bag played fast,
    the poses may trail the images by more than this in stream time."""
    min_images: int = 8
    """Paired frames needed before a build is tried."""
    max_images: int = 1000
    """Frames kept; later ones are counted as over the limit and skipped."""
    cell_m: float = 2.0
    """Height-field cell size of the proxy (m)."""
    extent_margin_m: float = 20.0
    """The proxy covers the pre-flight cameras' East-North bounding box grown by this margin
    (m): farther out the images see the scene only at grazing angles, and a proxy of the whole
    image footprint would have the planners cover ground nobody asked for. Negative = no
    limit."""
    area_of_interest: tuple[float, float, float, float] | None = None
    """(xmin, ymin, xmax, ymax) in map metres: the area to be mapped, which the proxy then
    covers instead of the cameras' box (the planners plan for the whole proxy)."""
    confident_points_per_cell: int = 20
    """Reconstructed points in a cell at which its vertices reach confidence 1."""
    reconstruction: ReconstructionConfig = dataclasses.field(default_factory=ReconstructionConfig)
    """The photogrammetry chain's settings (as the simulation lab's pre-flight)."""


@dataclass
class StreamProxy:
    """What a build produced."""

    mesh: trimesh.Trimesh
    vertex_confidence: np.ndarray
    """(V,) in [0, 1]: the share of ``confident_points_per_cell`` reconstructed points in the
    densest cell a vertex touches; 0 where the height field only filled a gap."""
    images_used: int
    images_registered: int
    points: int
    ground_z: float
    stats: dict
    preflight_dir: Path | None = None
    """The frames it used as a pre-flight folder (``recorded.json`` + ``images/00000.png``,
    undistorted, with their stream poses): what ``preflight_dir`` of recon_predictor and
    view_planner reads for the image branch."""


PREFLIGHT_FOLDER = "preflight"
"""Sub-folder of the builder's work dir where each build leaves its pre-flight folder."""


class StreamProxyBuilder:
    """Collects frames from a stream into ``workdir`` and builds proxies from them."""

    def __init__(self, workdir: Path, config: StreamProxyConfig | None = None):
        self.workdir = Path(workdir)
        self.config = config or StreamProxyConfig()
        self.camera: CameraModel | None = None
        self._undistort_maps = None
        self.skipped: Counter[str] = Counter()
        """Frames not used, by reason."""
        self.received = 0
        self._pose_stamps: list[float] = []
        self._poses: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending: list[tuple[float, Path]] = []
        """Images waiting for a pose: (stamp, file)."""
        self._before_camera: list[tuple] = []
        """Images that came before the camera info, held (raw) until it comes: a replayed bag
        or a driver may publish the first frames before CameraInfo is received."""
        self._frames: list[tuple[float, Path, np.ndarray, np.ndarray]] = []
        """Paired frames: (stamp, image file, position, rotation)."""
        self._stamps: set[float] = set()
        (self.workdir / "images").mkdir(parents=True, exist_ok=True)

    # --- the stream ----------------------------------------------------------------------
    def set_camera(self, camera: CameraModel) -> None:
        """The intrinsics (CameraInfo); images of another size are skipped from then on. With
        distortion, each image is undistorted to the camera's pinhole part as it arrives
        (OpenCV), so the reconstruction sees pinhole images."""
        self.camera = camera
        self._undistort_maps = None
        if camera.distortion:
            matrix = np.array([[camera.fx, 0.0, camera.cx - 0.5], [0.0, camera.fy, camera.cy - 0.5],
                               [0.0, 0.0, 1.0]])   # OpenCV's pixel centres are at integers
            self._undistort_maps = cv2.initUndistortRectifyMap(
                matrix, np.array(camera.distortion), None, matrix, (camera.width, camera.height),
                cv2.CV_32FC1)
        held, self._before_camera = self._before_camera, []
        for image in held:
            self._take_image(*image)

    def add_pose(self, stamp_s: float, position, rotation) -> None:
        """A camera pose in ``map``: centre (3,) and optical-to-map rotation (3, 3)."""
        position, rotation = np.asarray(position, float), np.asarray(rotation, float)
        if position.shape != (3,) or rotation.shape != (3, 3) or not (
                np.isfinite(position).all() and np.isfinite(rotation).all()):
            self.skipped["malformed pose"] += 1
            return
        if abs(np.linalg.det(rotation) - 1.0) > 1e-3:
            self.skipped["malformed pose"] += 1
            return
        index = bisect.bisect(self._pose_stamps, stamp_s)
        self._pose_stamps.insert(index, float(stamp_s))
        self._poses.insert(index, (position, rotation))
        self._pair_pending()

    def add_image(self, stamp_s: float, data: bytes | np.ndarray, width: int, height: int,
                  encoding: str) -> str | None:
        """One image (raw sensor_msgs/Image bytes); None when kept (or held until the camera
        info comes), else why it was skipped."""
        self.received += 1
        if self.camera is None and encoding in ENCODINGS:
            if len(self._before_camera) >= self.config.max_images:
                self.skipped["over the image limit"] += 1
                return "over the image limit"
            self._before_camera.append((stamp_s, bytes(data), width, height, encoding))
            return None
        return self._take_image(stamp_s, data, width, height, encoding)

    def _take_image(self, stamp_s: float, data: bytes | np.ndarray, width: int, height: int,
                    encoding: str) -> str | None:
        reason = self._image_problem(stamp_s, data, width, height, encoding)
        if reason is not None:
            self.skipped[reason] += 1
            return reason
        channels = ENCODINGS[encoding]
        pixels = np.frombuffer(bytes(data), dtype=np.uint8).reshape(height, width, channels)
        bgr = {"rgb8": lambda p: p[..., ::-1], "bgr8": lambda p: p,
               "mono8": lambda p: cv2.cvtColor(p, cv2.COLOR_GRAY2BGR)}[encoding](pixels)
        if self._undistort_maps is not None:
            bgr = cv2.remap(np.ascontiguousarray(bgr), *self._undistort_maps, cv2.INTER_LINEAR)
        path = self.workdir / "images" / f"{len(self._stamps):05d}_{stamp_s:.6f}.png"
        cv2.imwrite(str(path), np.ascontiguousarray(bgr))
        self._stamps.add(float(stamp_s))
        self._pending.append((float(stamp_s), path))
        self._pair_pending()
        return None

    def _image_problem(self, stamp_s, data, width, height, encoding) -> str | None:
        if encoding not in ENCODINGS:
            return "unsupported encoding"
        if (width, height) != (self.camera.width, self.camera.height):
            return "image size differs from the camera info"
        if len(data) != width * height * ENCODINGS[encoding]:
            return "malformed image"
        if not np.isfinite(stamp_s) or float(stamp_s) in self._stamps:
            return "duplicate stamp"
        if self._frames and stamp_s < max(f[0] for f in self._frames) - self.config.max_lag_s:
            return "out of order"
        if len(self._frames) + len(self._pending) >= self.config.max_images:
            return "over the image limit"
        return None

    def _pair_pending(self) -> None:
        """Pair waiting images with their nearest pose; give up on those the pose stream has
        passed by more than ``max_lag_s``."""
        newest_pose = self._pose_stamps[-1] if self._pose_stamps else -np.inf
        still = []
        for stamp, path in self._pending:
            pose = self._nearest_pose(stamp)
            if pose is not None:
                self._frames.append((stamp, path, *pose))
            elif newest_pose - stamp > self.config.max_lag_s:
                self.skipped["no pose within the tolerance"] += 1
                path.unlink(missing_ok=True)
            else:
                still.append((stamp, path))
        self._pending = still

    def _nearest_pose(self, stamp: float):
        index = bisect.bisect(self._pose_stamps, stamp)
        best, gap = None, self.config.stamp_tolerance_s
        for k in (index - 1, index):
            if 0 <= k < len(self._pose_stamps) and abs(self._pose_stamps[k] - stamp) <= gap:
                best, gap = self._poses[k], abs(self._pose_stamps[k] - stamp)
        return best

    @property
    def frames(self) -> int:
        """Images paired with a pose so far."""
        return len(self._frames)

    def progress(self) -> dict:
        """Counts for a progress topic: received, paired, waiting, skipped by reason."""
        return {"received": self.received, "paired": len(self._frames),
                "waiting_for_pose": len(self._pending),
                "waiting_for_camera_info": len(self._before_camera), "skipped": dict(self.skipped)}

    # --- the proxy -------------------------------------------------------------------------
    def build(self, ground_z: float | None = None, progress: bool = False) -> StreamProxy:
        """Reconstruct the frames so far and mesh them (ValueError when they cannot make one).
        ``ground_z``: the ground's height in ``map``; default the 2nd percentile of the points."""
        if self.camera is None or len(self._frames) < self.config.min_images:
            raise ValueError(f"{len(self._frames)} paired images; a proxy needs at least "
                             f"{self.config.min_images}")
        frames = sorted(list(self._frames), key=lambda f: f[0])  # a copy: the stream goes on
        views = ViewSet(np.array([f[2] for f in frames]), np.array([f[3] for f in frames]),
                        self.camera.pinhole)   # the images on disk are undistorted
        workdir = self.workdir / "reconstruction"
        shutil.rmtree(workdir, ignore_errors=True)
        extent = self.config.area_of_interest
        if extent is None and self.config.extent_margin_m >= 0:
            margin = self.config.extent_margin_m
            low = views.positions[:, :2].min(axis=0) - margin
            high = views.positions[:, :2].max(axis=0) + margin
            extent = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
        result = reconstruct([f[1] for f in frames], views, workdir, self.config.reconstruction,
                             progress=progress, dense_extent=extent)
        points = result.evaluated_points(extent)
        if len(points) == 0:
            raise ValueError(f"the {len(frames)} images reconstructed no points ({result.stats})")
        ground = float(np.percentile(points[:, 2], 2)) if ground_z is None else float(ground_z)
        mesh = proxy_from_points(points, ground_z=ground, cell=self.config.cell_m)
        return StreamProxy(mesh, self._confidence(mesh, points), len(frames),
                           result.num_registered, len(points), ground, result.stats,
                           self._write_preflight([f[1] for f in frames], views))

    def _write_preflight(self, images: list[Path], views: ViewSet) -> Path:
        """The build's frames as a pre-flight folder, written aside and then swapped in (a
        reader sees the old folder, none for a moment, or the new one; never a half-written
        one: PreflightWatcher keys on the new recorded.json)."""
        from recon_core.geometry.views_io import save_views

        final = self.workdir / PREFLIGHT_FOLDER
        partial = self.workdir / (PREFLIGHT_FOLDER + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        (partial / "images").mkdir(parents=True)
        for k, image in enumerate(images):
            shutil.copyfile(image, partial / "images" / f"{k:05d}.png")
        save_views(partial / "recorded.json", views, kind="recorded", source="preflight stream")
        shutil.rmtree(final, ignore_errors=True)
        partial.rename(final)
        return final

    def _confidence(self, mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
        """Per vertex: points in the densest of the (up to four) cells it is a corner of."""
        cell = self.config.cell_m
        origin = np.floor(points[:, :2].min(axis=0) / cell) * cell
        index = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
        counts = Counter(map(tuple, index))
        corner = np.rint((mesh.vertices[:, :2] - origin) / cell).astype(np.int64)
        best = np.zeros(len(corner))
        for dx in (-1, 0):
            for dy in (-1, 0):
                best = np.maximum(best, [counts.get((i + dx, j + dy), 0) for i, j in corner])
        return np.clip(best / self.config.confident_points_per_cell, 0.0, 1.0)
