"""Small synthetic scenes shared by the core tests."""

import numpy as np
import trimesh

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import look_at


def ground_plane(size=200.0):
    h = size / 2
    return trimesh.Trimesh([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]],
                           [[0, 1, 2], [0, 2, 3]], process=False)


def touching_houses_on_terrain():
    """Two 10 m cube houses sharing the wall x = 0, a third 2 m north of the west one (an
    alley), on a 60 m terrain slab that runs on under them, as terrain does in city models."""
    ground = trimesh.creation.box(extents=(60.0, 60.0, 0.2))
    ground.apply_translation([0.0, 0.0, -0.1])
    houses = []
    for x, y in ((-5.0, 0.0), (5.0, 0.0), (-5.0, 12.0)):
        house = trimesh.creation.box(extents=(10.0, 10.0, 10.0))
        house.apply_translation([x, y, 5.0])
        houses.append(house)
    return trimesh.util.concatenate([ground, *houses])


def views_looking_at(positions, target, camera=None):
    camera = camera or CameraModel.from_hfov(800, 600, 60.0)
    positions = np.asarray(positions, float)
    return ViewSet(positions, np.stack([look_at(p, target) for p in positions]), camera)


def views_on_arc(target, distance, angles_deg, azimuth_deg=0.0):
    """Views at ``distance`` from target, tilted by each angle from the vertical in the plane
    of the given azimuth, all looking at the target."""
    target = np.asarray(target, float)
    az = np.radians(azimuth_deg)
    positions = [target + distance * np.array([np.sin(np.radians(a)) * np.cos(az),
                                               np.sin(np.radians(a)) * np.sin(az),
                                               np.cos(np.radians(a))]) for a in angles_deg]
    return views_looking_at(positions, target)
