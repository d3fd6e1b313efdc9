"""Procedural surface appearance per material, evaluated at ray hit points (no texture images).

Everything is a function of the world position (and the face normal), so a surface looks the
same from every view, as photogrammetry needs. The patterns include the hard cases the paper
names: identical window grids and curtain walls (repetitive), and near-uniform render or
concrete (weakly textured).
"""

from __future__ import annotations

import numpy as np

from recon_core.sim.scenes import (
    FACADE,
    FACADE_REPETITIVE,
    GROUND,
    ROOF,
    VEGETATION,
    WEAK_TEXTURE,
)

_PRIMES = np.array([73856093, 19349663, 83492791], dtype=np.int64)


def hash01(cells: np.ndarray, seed: int) -> np.ndarray:
    """A reproducible pseudo-random value in [0, 1) per integer cell (N, k), k <= 3."""
    cells = np.asarray(cells, dtype=np.int64)
    h = np.full(len(cells), (seed * 2654435761) & 0xFFFFFFFF, dtype=np.int64)
    for axis in range(cells.shape[1]):
        h ^= (cells[:, axis] * _PRIMES[axis]) & 0xFFFFFFFF
        h = (h * 0x45D9F3B) & 0xFFFFFFFF
        h ^= h >> 16
    return (h & 0xFFFFFF).astype(np.float64) / float(1 << 24)


def value_noise(points: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) with features about ``scale`` metres across; 2-D or 3-D
    by the number of columns of ``points`` (2-D is half the work, for flat ground)."""
    q = np.asarray(points, dtype=np.float64) / scale
    base = np.floor(q)
    f = q - base
    f = f * f * (3.0 - 2.0 * f)
    base = base.astype(np.int64)
    dims = q.shape[1]
    weights = [(1.0 - f[:, axis], f[:, axis]) for axis in range(dims)]
    out = np.zeros(len(q))
    for corner in range(1 << dims):
        offset = [(corner >> axis) & 1 for axis in range(dims)]
        weight = weights[0][offset[0]]
        for axis in range(1, dims):
            weight = weight * weights[axis][offset[axis]]
        out += weight * hash01(base + np.asarray(offset), seed)
    return out


def fractal_noise(points: np.ndarray, scale: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Sum of value noise at halving scales, in [0, 1)."""
    total, norm, amplitude = np.zeros(len(points)), 0.0, 1.0
    for octave in range(octaves):
        total += amplitude * value_noise(points, scale / 2**octave, seed + 101 * octave)
        norm += amplitude
        amplitude *= 0.5
    return total / norm


def facade_coordinates(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s, t): horizontal distance along the wall and height, for window grids."""
    horizontal = np.cross(np.array([0.0, 0.0, 1.0]), normals)
    length = np.linalg.norm(horizontal, axis=1, keepdims=True)
    horizontal = np.where(length > 1e-6, horizontal / np.maximum(length, 1e-12), [1.0, 0.0, 0.0])
    return np.einsum("ij,ij->i", points, horizontal), points[:, 2]


def _palette(groups: np.ndarray, seed: int, colours: np.ndarray) -> np.ndarray:
    """One colour of ``colours`` per building (connected part of the mesh)."""
    pick = (hash01(groups[:, None], seed) * len(colours)).astype(int)
    return colours[np.minimum(pick, len(colours) - 1)]


WALL_COLOURS = np.array([[0.62, 0.45, 0.35], [0.75, 0.70, 0.62], [0.55, 0.52, 0.50],
                         [0.80, 0.76, 0.66], [0.48, 0.33, 0.27]])
ROOF_COLOURS = np.array([[0.35, 0.33, 0.32], [0.52, 0.25, 0.18], [0.42, 0.42, 0.40]])


def _facade(points, normals, groups, seed, repetitive: bool) -> np.ndarray:
    s, t = facade_coordinates(points, normals)
    if repetitive:  # curtain wall: one identical glass panel everywhere
        bay, floor_h = 1.5, 3.5
        glass = ((s / bay) % 1.0 > 0.06) & ((t / floor_h) % 1.0 > 0.1)
        wall = np.tile([0.55, 0.58, 0.60], (len(points), 1))
        pane = np.tile([0.20, 0.26, 0.32], (len(points), 1))
        return np.where(glass[:, None], pane, wall)
    bay = 2.4 + 1.2 * hash01(groups[:, None], seed + 7)
    floor_h = 3.2
    u, v = (s / bay) % 1.0, (t / floor_h) % 1.0
    window = (u > 0.22) & (u < 0.78) & (v > 0.3) & (v < 0.82) & (t > 1.0)
    window_cell = np.stack([np.floor(s / bay), np.floor(t / floor_h)], axis=1).astype(np.int64)
    lit = 0.6 + 0.8 * hash01(window_cell, seed + 11)  # curtains, reflections: each window differs
    base = _palette(groups, seed, WALL_COLOURS)
    grain = 0.75 + 0.5 * fractal_noise(points, 0.6, seed + 3)
    wall = base * grain[:, None]
    pane = np.array([0.12, 0.14, 0.17]) * lit[:, None] * (0.8 + 0.4 * value_noise(points, 0.4, seed))[:, None]
    return np.where(window[:, None], pane, wall)


def _roof(points, normals, groups, seed) -> np.ndarray:
    base = _palette(groups, seed + 5, ROOF_COLOURS)
    gravel = 0.7 + 0.6 * fractal_noise(points, 0.5, seed + 13)
    stains = 0.8 + 0.4 * value_noise(points, 6.0, seed + 17)
    pitched = np.abs(normals[:, 2]) < 0.95
    tiles = np.where(pitched, 0.85 + 0.3 * ((points[:, 2] / 0.35) % 1.0 > 0.5), 1.0)
    return base * (gravel * stains * tiles)[:, None]


def _ground(points, seed) -> np.ndarray:
    flat = points[:, :2]  # ground is near-planar: 2-D noise
    grassiness = value_noise(flat, 25.0, seed + 19)
    detail = fractal_noise(flat, 0.8, seed + 23)
    asphalt = np.array([0.30, 0.30, 0.31]) * (0.7 + 0.6 * detail)[:, None]
    grass = np.array([0.25, 0.38, 0.16]) * (0.5 + 1.0 * detail)[:, None]
    mix = np.clip((grassiness - 0.45) * 6.0, 0.0, 1.0)[:, None]
    return asphalt * (1 - mix) + grass * mix


def _vegetation(points, seed) -> np.ndarray:
    leaves = fractal_noise(points, 0.4, seed + 31, octaves=2)
    return np.array([0.16, 0.32, 0.10]) * (0.4 + 1.2 * leaves)[:, None]


def _weak(points, seed) -> np.ndarray:
    return np.array([0.78, 0.78, 0.76]) * (0.98 + 0.04 * value_noise(points, 2.0, seed + 37))[:, None]


def albedo(materials: np.ndarray, points: np.ndarray, normals: np.ndarray, groups: np.ndarray,
           seed: int = 0) -> np.ndarray:
    """Linear RGB reflectance in [0, 1] per hit point (N, 3); ``groups`` (one integer per
    point, e.g. the building it belongs to) gives each building its own colours."""
    materials, groups = np.asarray(materials), np.asarray(groups, dtype=np.int64)
    out = np.zeros((len(points), 3))
    shaders = {
        GROUND: lambda p, n, g: _ground(p, seed),
        FACADE: lambda p, n, g: _facade(p, n, g, seed, repetitive=False),
        FACADE_REPETITIVE: lambda p, n, g: _facade(p, n, g, seed, repetitive=True),
        ROOF: lambda p, n, g: _roof(p, n, g, seed),
        VEGETATION: lambda p, n, g: _vegetation(p, seed),
        WEAK_TEXTURE: lambda p, n, g: _weak(p, seed),
    }
    for material, shade in shaders.items():
        chosen = materials == material
        if chosen.any():
            out[chosen] = shade(points[chosen], normals[chosen], groups[chosen])
    return np.clip(out, 0.0, 1.0)
