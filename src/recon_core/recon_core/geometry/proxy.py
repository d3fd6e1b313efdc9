"""Building the proxy the planners work on, from whatever the site offers.

Sources are registered by name so the proxy builder node can switch between them with a
parameter: ``file`` (mesh, CityJSON, GeoJSON footprints) now; a pre-flight image stream
(images + poses -> photogrammetry -> mesh) plugs in as another entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import trimesh

from recon_core.geometry.meshes import load_scene
from recon_core.geometry.sampling import SamplePoints, sample_surface

LEVELS = {"box": 0, "coarse": 1, "inter": 2, "fine": 3}
"""Proxy levels of the paper, with the ProxyMesh.LEVEL_* values."""


@dataclass
class Proxy:
    mesh: trimesh.Trimesh
    samples: SamplePoints
    level: str
    source: str
    origin: tuple[float, float, float]


def level_for(path: str, level: str) -> str:
    """The proxy level: as given, or guessed from the file (footprints are boxes; city models
    and meshes are taken as fine unless said otherwise)."""
    if level:
        if level not in LEVELS:
            raise ValueError(f"unknown proxy level {level!r}; expected one of {sorted(LEVELS)}")
        return level
    return "box" if str(path).lower().endswith(".geojson") else "fine"


def proxy_from_file(path: str, spacing: float, seed: int = 0, crop=None,
                    crop_size: float | None = None, level: str = "",
                    origin: tuple[float, float, float] | None = None) -> Proxy:
    scene = load_scene(path, crop=crop, crop_size=crop_size, origin=origin)
    samples = sample_surface(scene.mesh, spacing, seed=seed)
    return Proxy(scene.mesh, samples, level_for(path, level), str(path), scene.origin)
