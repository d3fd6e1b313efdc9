"""The views file (VIEWS.json): a camera and a list of viewpoints in the ENU ``map`` frame.

    {"camera": {"width": 800, "height": 600, "fx": 700, "fy": 700, "cx": 400, "cy": 300},
     "views": [{"position": [x, y, z], "orientation_xyzw": [x, y, z, w]}, ...]}

Orientation is the camera optical frame (x right, y down, z forward) in ``map``. Extra
top-level keys (origin, planner, stats) are kept by writers and ignored by readers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from recon_core.geometry.camera import CameraModel, ViewSet


def views_from_dict(data: dict) -> ViewSet:
    if "camera" not in data or "views" not in data:
        raise ValueError("a views file needs 'camera' and 'views'")
    camera = CameraModel.from_dict(data["camera"])
    try:
        positions = np.array([v["position"] for v in data["views"]], dtype=float).reshape(-1, 3)
        quats = np.array([v["orientation_xyzw"] for v in data["views"]], dtype=float).reshape(-1, 4)
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"each view needs 'position' [x, y, z] and 'orientation_xyzw' "
                         f"[x, y, z, w]: {error}") from None
    if not np.all(np.isfinite(positions)):
        raise ValueError("view positions must be finite")
    return ViewSet.from_quaternions(positions, quats, camera)


def views_to_dict(views: ViewSet, **extra) -> dict:
    quats = views.quaternions
    return {"camera": views.camera.to_dict(),
            "views": [{"position": [round(float(c), 6) for c in p],
                       "orientation_xyzw": [round(float(c), 9) for c in q]}
                      for p, q in zip(views.positions, quats)],
            **extra}


def load_views(path: str | Path) -> ViewSet:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read views file {path}: {error}") from error
    return views_from_dict(data)


def save_views(path: str | Path, views: ViewSet, **extra) -> None:
    Path(path).write_text(json.dumps(views_to_dict(views, **extra), indent=1), encoding="utf-8")
