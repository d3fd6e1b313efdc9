"""Pictures the simulated drone takes in flight, rendered at its true poses.

A real drone's camera fires at each trigger and its driver streams the images into the graph.
In simulation, ``recon_core.flight.vehicle_sim`` writes each trigger to its capture log (a JSON
line: where the vehicle was and how its gimbal pointed); ``CaptureLogTail`` reads those lines
as they come, and ``InflightCamera`` renders each photo with the simulation lab's renderer,
scene, camera and texture seed, so that in-flight images match the lab's renders of the same
block (``scripts/demo.py``, ``recon_core.sim.preflight_bag``). Poses are in the scene's ``map``
frame (ENU around ``scene.origin``), rotations optical-to-map (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

from recon_core.geometry.frames import geodetic_to_enu, gimbal_to_optical
from recon_core.sim.dataset import SceneSpec, SimConfig, load_sim_scene
from recon_core.sim.planner_eval import PlannerEvalConfig, scene_spec
from recon_core.sim.render import RenderConfig, Renderer

POSE_KEYS = ("latitude_deg", "longitude_deg", "absolute_altitude_m", "gimbal_yaw_deg",
             "gimbal_pitch_deg")
"""What a capture-log line must hold to be rendered."""


class CaptureLogTail:
    """The complete lines appended to a JSON-lines file since the last poll.

    A line still being written stays for the next poll; a line that is not a JSON object is
    skipped and counted in ``skipped``. A file that shrank was restarted (the vehicle truncates
    it on start): it is read again from its beginning.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.skipped = 0
        self._offset = 0
        self._partial = b""

    def poll(self) -> list[dict]:
        try:
            with open(self.path, "rb") as handle:
                if handle.seek(0, os.SEEK_END) < self._offset:
                    self._offset, self._partial = 0, b""
                handle.seek(self._offset)
                chunk = handle.read()
        except FileNotFoundError:
            return []
        self._offset += len(chunk)
        *lines, self._partial = (self._partial + chunk).split(b"\n")
        entries = []
        for line in lines:
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
            except (UnicodeDecodeError, json.JSONDecodeError):
                entry = None
            if isinstance(entry, dict):
                entries.append(entry)
            else:
                self.skipped += 1
        return entries


def photo_pose(photo: dict, origin: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A capture-log photo's camera position (3,) and optical-to-map rotation (3, 3) in the map
    around ``origin``; ValueError if the line lacks a finite pose."""
    missing = [key for key in POSE_KEYS if not _finite_number(photo.get(key))]
    if missing:
        raise ValueError(f"no finite {', '.join(missing)}")
    position = geodetic_to_enu(np.array([photo["latitude_deg"], photo["longitude_deg"],
                                         photo["absolute_altitude_m"]], dtype=float), origin)
    rotation = gimbal_to_optical(photo["gimbal_yaw_deg"], photo["gimbal_pitch_deg"])
    return position, rotation


def _finite_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


class InflightCamera:
    """The lab's camera over one scene: renders capture-log photos at their true poses."""

    def __init__(self, spec: SceneSpec, config: SimConfig):
        self.scene = load_sim_scene(spec)
        self.camera = config.camera
        self._renderer = Renderer(self.scene, RenderConfig(texture_seed=config.seed))

    @classmethod
    def for_block(cls, scene: str | Path, crop_size: float) -> InflightCamera:
        """The scene, crop, camera and seed ``scripts/demo.py`` renders its flights with."""
        spec = scene_spec(str(scene), crop_size=crop_size)
        lab = PlannerEvalConfig(scene=spec)
        return cls(spec, dataclasses.replace(lab.sim, scenes=[spec], proxy_levels=()))

    def capture(self, photo: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The photo's image (H x W x 3 uint8 RGB, clean), position and rotation."""
        position, rotation = photo_pose(photo, self.scene.origin)
        image = self._renderer.render(position, rotation, self.camera).image
        return image, position, rotation
