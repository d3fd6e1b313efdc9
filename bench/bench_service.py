"""The prediction service's round trip against the same prediction in-process: a
recon_predictor process on the bundled Den Haag block (300 m), called over real DDS
(localhost) with 10,000 points x 200 views, for `smith` and `learned`.

    .venv/bin/python bench/bench_service.py      # prints the results; run(results) adds them
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
from common import best_of, grid_views

from recon_core.data import DEN_HAAG
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.meshes import load_scene
from recon_core.geometry.sampling import sample_surface
from recon_core.prediction.predictors import PredictionEngine

POINTS, VIEWS, CROP_M = 10_000, 200, 300.0
CAMERA = CameraModel.from_hfov(800, 600, 70.0)


def _views(rng: np.random.Generator) -> ViewSet:
    """VIEWS of a nadir + 4-oblique grid at 60 m over the block, picked at random."""
    views = grid_views(30.0, 60.0, 90.0, CAMERA)
    return views.subset(rng.choice(len(views), VIEWS, replace=False))


def _compare(call, predict) -> dict:
    """``call()`` (the service: values and its compute time) against ``predict()`` (in-process)."""
    deadline = time.monotonic() + 60.0  # the proxy loads after the service is up
    while True:
        try:
            served, _ = call()
            break
        except RuntimeError:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)
    server_times = []
    round_trip = best_of(lambda: server_times.append(call()[1]))
    in_process = best_of(predict)
    return {"round_trip_s": round_trip, "in_process_s": in_process,
            "server_compute_s": min(server_times), "overhead_s": round_trip - min(server_times),
            "max_abs_difference": float(np.abs(served - predict().values.astype(np.float32)).max())}


def run(results: dict) -> None:
    """Add results["prediction_service"]: per predictor, the round trip (request built,
    sent, predicted, answered, read back) and the in-process prediction, best of 3."""
    import rclpy

    from recon_core.msgconv import fill_camera, float32_field
    from recon_interfaces.srv import PredictReconstructability

    rng = np.random.default_rng(0)
    scene = load_scene(DEN_HAAG, crop_size=CROP_M)
    samples = sample_surface(scene.mesh, 2.0, seed=0)
    pick = rng.choice(len(samples), POINTS, replace=False)
    points, normals = samples.positions[pick], samples.normals[pick]
    views = _views(rng)
    engine = PredictionEngine(scene.mesh, samples)

    log = Path(tempfile.mkdtemp()) / "recon_predictor.log"
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    with open(log, "w") as out:
        server = subprocess.Popen(
            [sys.executable, "-m", "recon_predictor_node.node", "--ros-args",
             "-p", f"proxy_path:={DEN_HAAG}", "-p", f"crop_size:={CROP_M}", "-p", "sample_spacing:=4.0"],
            stdout=out, stderr=subprocess.STDOUT, env=env)
    rclpy.init()
    node = rclpy.create_node("bench_service_client")
    try:
        client = node.create_client(PredictReconstructability, "/recon_predictor/predict")
        if not client.wait_for_service(timeout_sec=120.0):
            raise RuntimeError(f"recon_predictor did not come up:\n{log.read_text()}")

        def call(predictor: str):
            request = PredictReconstructability.Request()
            request.predictor = predictor
            fill_camera(request.camera, CAMERA)
            request.points, request.normals = float32_field(points), float32_field(normals)
            request.view_positions = float32_field(views.positions)
            request.view_orientations = float32_field(views.quaternions)
            future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=300.0)
            response = future.result()
            if response is None or response.error_code != response.OK:
                raise RuntimeError(f"{predictor}: {response and response.message}")
            return np.asarray(response.reconstructability), response.compute_time_s

        entry = {"points": POINTS, "views": VIEWS, "scene": f"Den Haag, {CROP_M:.0f} m block"}
        for predictor in ("smith", "learned"):
            entry[predictor] = _compare(partial(call, predictor), partial(
                engine.predict, predictor, points, normals, views))
        results["prediction_service"] = entry
    finally:
        node.destroy_node()
        rclpy.shutdown()
        server.terminate()
        server.wait(30)


if __name__ == "__main__":
    measured: dict = {}
    run(measured)
    print(json.dumps(measured, indent=1))
