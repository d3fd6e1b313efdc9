"""Helpers shared by the benchmarks."""

import time

import numpy as np

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import gimbal_to_optical


def best_of(fn, repeats: int = 3) -> float:
    """The shortest wall time of ``repeats`` calls of ``fn`` (s): the least disturbed run."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def grid_views(spacing: float, altitude: float, extent: float, camera: CameraModel) -> ViewSet:
    """A nadir + 4-oblique grid over [-extent, extent]^2 at ``altitude``, every ``spacing`` m."""
    positions, rotations = [], []
    coords = np.arange(-extent, extent + 1e-6, spacing)
    for x in coords:
        for y in coords:
            for heading, pitch in ((0, -90), (0, -45), (90, -45), (180, -45), (270, -45)):
                positions.append([x, y, altitude])
                rotations.append(gimbal_to_optical(heading, pitch))
    return ViewSet(np.array(positions), np.array(rotations), camera)
