"""Ray-cast rendering of simulated flights, with the degradations of a real one.

Images are rendered at the *true* camera poses; the poses a reconstruction is given are the
*recorded* ones, perturbed like a GNSS/INS log. Images get exposure changes, blur and sensor
noise. Without these, photogrammetry on synthetic images is unrealistically exact (README, simulation lab).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.visibility import RayCaster
from recon_core.sim.scenes import GROUND, SimScene
from recon_core.sim.textures import albedo

SKY = -1
BEYOND_SCENE = -2


@dataclass
class Lighting:
    """A sunny day: one sun with cast shadows, sky light, a sky gradient behind everything."""

    sun_azimuth_deg: float = 135.0
    """Clockwise from North."""
    sun_elevation_deg: float = 50.0
    ambient: float = 0.35
    """Share of sky light, which reaches shadows too."""
    shadows: bool = True
    sky_top: tuple[float, float, float] = (0.45, 0.62, 0.88)
    sky_horizon: tuple[float, float, float] = (0.80, 0.86, 0.93)

    @property
    def sun_direction(self) -> np.ndarray:
        """Unit vector from a surface towards the sun, ENU."""
        az, el = math.radians(self.sun_azimuth_deg), math.radians(self.sun_elevation_deg)
        return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


@dataclass
class ImageDegradation:
    """What a real camera adds to an image, drawn per image."""

    exposure_sigma: float = 0.12
    """Std of the log exposure gain (auto-exposure changing between frames)."""
    blur_sigma_max_px: float = 0.8
    """Gaussian blur (motion, focus) with sigma uniform in [0, max]."""
    read_noise: float = 0.006
    """Std of additive sensor noise, in linear intensity [0, 1]."""
    shot_noise: float = 0.012
    """Std of signal-dependent noise at intensity 1 (scales with sqrt of the signal)."""


@dataclass
class PoseNoise:
    """Error of the recorded camera poses (a GNSS/INS log), drawn per image."""

    horizontal_sigma_m: float = 0.3
    vertical_sigma_m: float = 0.5
    attitude_sigma_deg: float = 0.5


POSE_NOISE_PRESETS = {
    "none": PoseNoise(0.0, 0.0, 0.0),
    "rtk": PoseNoise(0.02, 0.03, 0.1),
    "gnss": PoseNoise(),
}
"""Named pose-noise levels: exact poses, RTK GNSS, standard GNSS with a consumer INS."""

IMAGE_DEGRADATION_PRESETS = {
    "none": ImageDegradation(0.0, 0.0, 0.0, 0.0),
    "camera": ImageDegradation(),
}


@dataclass
class RenderConfig:
    lighting: Lighting = field(default_factory=Lighting)
    degradation: ImageDegradation = field(default_factory=ImageDegradation)
    gamma: float = 2.2
    """Display gamma applied before quantising to 8 bits."""
    texture_seed: int = 0


@dataclass
class RenderedImage:
    image: np.ndarray
    """H x W x 3 uint8, RGB."""
    depth: np.ndarray
    """H x W float32 metres along the optical axis; inf for sky."""
    face: np.ndarray
    """H x W int32 face id of the scene mesh; SKY, or BEYOND_SCENE for the ground plane that
    continues past the scene's edge."""


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """(H*W, 3) unit ray directions in the optical frame, row-major, through pixel centres.

    Pixel (i, j) spans [j, j+1) x [i, i+1) in COLMAP's convention, so its centre is at
    (j + 0.5, i + 0.5) and the principal point cx, cy is in the same coordinates.
    """
    u = np.arange(camera.width) + 0.5
    v = np.arange(camera.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy,
                     np.ones_like(uu)], axis=-1).reshape(-1, 3)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


class Renderer:
    """Renders one scene from any camera pose; the BVH is built once."""

    def __init__(self, scene: SimScene, config: RenderConfig | None = None):
        self.scene = scene
        self.config = config or RenderConfig()
        self.caster = RayCaster(scene.mesh)
        self._normals = np.asarray(scene.mesh.face_normals)
        self._materials = np.asarray(scene.face_material)
        # Buildings are the connected parts of the mesh: each gets its own colours.
        self._groups = trimesh.graph.connected_component_labels(
            scene.mesh.face_adjacency, node_count=len(scene.mesh.faces))
        self._rays: dict[tuple, np.ndarray] = {}

    def render(self, position: np.ndarray, rotation: np.ndarray, camera: CameraModel,
               rng: np.random.Generator | None = None) -> RenderedImage:
        """One image from the camera at ``position`` with optical-to-map ``rotation``;
        degradations are drawn from ``rng`` (None = a clean image)."""
        key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
        if key not in self._rays:
            self._rays = {key: pixel_rays(camera)}
        rays_cam = self._rays[key]
        rotation = np.asarray(rotation, dtype=float)
        directions = rays_cam @ rotation.T
        origins = np.broadcast_to(np.asarray(position, dtype=float), directions.shape)
        face, distance = self.caster.first_hit(origins, directions)
        # The world goes on beyond the scene: rays that miss it downwards meet the ground plane.
        beyond = (face < 0) & (directions[:, 2] < -1e-6)
        distance[beyond] = (self.scene.ground_z - origins[beyond, 2]) / directions[beyond, 2]
        beyond &= distance > 0
        face[beyond] = BEYOND_SCENE
        hit = face != SKY
        points = origins[hit] + directions[hit] * distance[hit, None]
        on_mesh = face[hit] >= 0
        normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
        normals[on_mesh] = self._normals[face[hit][on_mesh]]
        facing = np.einsum("ij,ij->i", normals, directions[hit]) > 0
        normals[facing] *= -1.0  # shade the side the camera sees
        materials = np.full(len(points), GROUND, dtype=self._materials.dtype)
        materials[on_mesh] = self._materials[face[hit][on_mesh]]
        groups = np.full(len(points), -1, dtype=np.int64)
        groups[on_mesh] = self._groups[face[hit][on_mesh]]

        light = self.config.lighting
        colour = np.empty((len(directions), 3))
        reflectance = albedo(materials, points, normals, groups, self.config.texture_seed)
        sun = light.sun_direction
        direct = np.clip(normals @ sun, 0.0, None)
        if light.shadows:
            lit = direct > 0
            shadow_origins = points[lit] + normals[lit] * 0.05
            blocked = self.caster.occluded(shadow_origins, np.broadcast_to(sun, shadow_origins.shape),
                                           np.full(len(shadow_origins), 1e4))
            direct[np.nonzero(lit)[0][blocked]] = 0.0
        colour[hit] = reflectance * (light.ambient + (1.0 - light.ambient) * 1.4 * direct)[:, None]
        elevation = np.clip(directions[~hit, 2], 0.0, 1.0)[:, None]
        colour[~hit] = (np.asarray(light.sky_horizon) * (1 - elevation)
                        + np.asarray(light.sky_top) * elevation)

        image = colour.reshape(camera.height, camera.width, 3)
        if rng is not None:
            image = self._degrade(image, rng)
        encoded = np.clip(image, 0.0, 1.0) ** (1.0 / self.config.gamma)
        depth = np.full(len(directions), np.inf, dtype=np.float32)
        depth[hit] = (distance[hit] * rays_cam[hit, 2]).astype(np.float32)
        return RenderedImage((encoded * 255.0 + 0.5).astype(np.uint8),
                             depth.reshape(camera.height, camera.width),
                             face.reshape(camera.height, camera.width).astype(np.int32))

    def _degrade(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = self.config.degradation
        image = image * math.exp(rng.normal(0.0, d.exposure_sigma)) if d.exposure_sigma else image
        sigma = rng.uniform(0.0, d.blur_sigma_max_px) if d.blur_sigma_max_px else 0.0
        if sigma > 0.05:
            image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma)
        noise = np.sqrt(d.read_noise**2 + d.shot_noise**2 * np.clip(image, 0.0, None))
        return image + noise * rng.standard_normal(image.shape)


def perturb_poses(views: ViewSet, noise: PoseNoise, rng: np.random.Generator) -> ViewSet:
    """The poses a flight log would record for ``views``: position and attitude errors."""
    n = len(views)
    offsets = rng.normal(0.0, 1.0, (n, 3)) * [noise.horizontal_sigma_m, noise.horizontal_sigma_m,
                                              noise.vertical_sigma_m]
    angles = np.radians(noise.attitude_sigma_deg) * rng.normal(0.0, 1.0, (n, 3))
    rotations = np.array([_small_rotation(a) @ r for a, r in zip(angles, views.rotations, strict=True)])
    return ViewSet(views.positions + offsets, rotations.reshape(-1, 3, 3), views.camera)


def _small_rotation(rotation_vector: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues)."""
    matrix, _ = cv2.Rodrigues(np.asarray(rotation_vector, dtype=np.float64).reshape(3, 1))
    return matrix
