"""Throughput of the learned predictor's spatial network, paper-sized, as shipped and at the
retraining candidates' smaller sizes (random weights: the cost does not depend on the
values), next to the machine's matmul rate measured in the same run and the Smith heuristic
on the same request; of `learned_images` with its pre-flight images; and of training steps
(epochs/hour at the shipped run's epoch size).

    .venv/bin/python bench/bench_learned.py      # prints the results; run(results) adds them
"""

from __future__ import annotations

import json
import time
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
import trimesh

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.frames import look_at
from recon_core.geometry.visibility import RayCaster, Visibility
from recon_core.prediction import image_branch, learned
from recon_core.prediction.heuristics import smith_reconstructability

POINTS = 2048
VIEW_COUNTS = (30, 100)
PREFLIGHT_IMAGES = 20
PREFLIGHT_CAMERA = CameraModel.from_hfov(640, 480, 70.0)
TRAIN_BATCH = 256
EPOCH_POINTS = 40_000
"""Points per epoch of the shipped run (its model card)."""


def _matmul_gflops(dtype: torch.dtype, size: int = 2048, seconds: float = 1.0) -> float:
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    a @ b
    started, count = time.perf_counter(), 0
    while time.perf_counter() - started < seconds:
        a @ b
        count += 1
    return 2 * size ** 3 * count / (time.perf_counter() - started) / 1e9


def _request(views_per_point: int, rng: np.random.Generator):
    """POINTS points on the ground, each seen by the same ``views_per_point`` oblique views."""
    points = np.c_[rng.uniform(-20, 20, (POINTS, 2)), np.zeros(POINTS)]
    normals = np.tile([0.0, 0.0, 1.0], (POINTS, 1))
    views = _ring(views_per_point, 60.0, 50.0, CameraModel.from_hfov(800, 600, 70.0))
    indptr = np.arange(POINTS + 1, dtype=np.int64) * views_per_point
    visibility = Visibility(indptr, np.tile(np.arange(views_per_point, dtype=np.int32), POINTS),
                            views_per_point)
    return points, normals, views, visibility


def _rate(fn, repeats: int = 2) -> float:
    fn()
    started = time.perf_counter()
    for _ in range(repeats):
        fn()
    return POINTS * repeats / (time.perf_counter() - started)


def _measure(config: learned.NetworkConfig, views_per_point: int, rng) -> dict:
    points, normals, views, visibility = _request(views_per_point, rng)
    row = {}
    for precision in ("fp32", "bf16"):
        net = learned.cast_for_precision(learned.SpatialNet(config).eval(), precision)
        rate = _rate(partial(learned.predict_points, net, points, normals, views, visibility,
                             1024, "cpu"))
        row[f"{precision}_points_per_s"] = rate
        row[f"{precision}_gflops"] = rate * learned.spatial_flops_per_point(
            config, views_per_point) / 1e9
    row["smith_points_per_s"] = _rate(partial(smith_reconstructability, points, normals,
                                              views.positions, visibility), repeats=1)
    for precision in ("fp32", "bf16"):  # the goal: never slower than smith (>= 1)
        row[f"{precision}_over_smith"] = row[f"{precision}_points_per_s"] / row["smith_points_per_s"]
    return row


def _ring(count: int, radius: float, height: float, camera: CameraModel) -> ViewSet:
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    positions = np.c_[radius * np.cos(angles), radius * np.sin(angles), np.full(count, height)]
    return ViewSet(positions, np.stack([look_at(p, [0.0, 0.0, 0.0]) for p in positions]), camera)


def _measure_images(rng) -> dict:
    """learned_images on the K = 30 request over a ground plane, with PREFLIGHT_IMAGES
    pre-flight images (random pixels: the cost does not depend on them) that all see it:
    their feature maps, a first request (the points' pre-flight tokens cast and sampled),
    a repeated one (tokens cached, as a planner's evaluator asks), and `learned` alone."""
    from recon_core.prediction.models import SHIPPED_IMAGE_WEIGHTS

    model = image_branch.load_image_weights(SHIPPED_IMAGE_WEIGHTS)
    ground = trimesh.Trimesh([[-200, -200, 0], [200, -200, 0], [200, 200, 0], [-200, 200, 0]],
                             [[0, 1, 2], [0, 2, 3]])
    caster = RayCaster(ground)
    points, normals, views, visibility = _request(30, rng)
    preflight = _ring(PREFLIGHT_IMAGES, 50.0, 80.0, PREFLIGHT_CAMERA)
    images = [rng.integers(0, 256, (PREFLIGHT_CAMERA.height, PREFLIGHT_CAMERA.width, 3), np.uint8)
              for _ in range(PREFLIGHT_IMAGES)]
    started = time.perf_counter()
    maps = image_branch.feature_maps(model.features, images)
    maps_s = time.perf_counter() - started

    def predict(cache):
        image_branch.predict_with_images(model, points, normals, views, visibility, preflight,
                                         maps, caster, 1024, "cpu", cache)

    cache = image_branch.TokenCache()
    return {"preflight_images": PREFLIGHT_IMAGES,
            "image_size": [PREFLIGHT_CAMERA.width, PREFLIGHT_CAMERA.height],
            "feature_maps_images_per_s": PREFLIGHT_IMAGES / maps_s,
            "first_request_points_per_s": _rate(lambda: predict(image_branch.TokenCache()), 1),
            "cached_tokens_points_per_s": _rate(lambda: predict(cache)),
            "learned_alone_points_per_s": _rate(partial(
                learned.predict_points, model.spatial.net, points, normals, views, visibility,
                1024, "cpu"))}


def _measure_training(config: learned.NetworkConfig, views_per_point: int, bf16: bool) -> dict:
    """Training steps as learning/train.py takes them (autocast, BCE + L1, AdamW) on
    TRAIN_BATCH random points of ``views_per_point`` views."""
    net = learned.SpatialNet(config).train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4)
    features = torch.randn(TRAIN_BATCH, views_per_point, config.num_features)
    valid = torch.ones(TRAIN_BATCH, views_per_point, dtype=torch.bool)
    targets = torch.rand(TRAIN_BATCH, 2)

    def step():
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            outputs = net(features, valid).float()
        loss = F.binary_cross_entropy_with_logits(outputs[:, 1], targets[:, 1]) + \
            F.l1_loss(outputs[:, 0], targets[:, 0])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step()
    started, steps = time.perf_counter(), 0
    while time.perf_counter() - started < 3.0:
        step()
        steps += 1
    rate = TRAIN_BATCH * steps / (time.perf_counter() - started)
    return {"points_per_s": rate, "epochs_per_hour": 3600 * rate / EPOCH_POINTS}


def run(results: dict) -> None:
    """Add results["learned_predictor"]: points/s per view count and precision, the matmul
    GFLOP/s of this run, what precision "auto" picks here, and Smith's points/s on the same
    requests."""
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    from recon_core.learning.config import PRESETS
    from recon_core.prediction.models import SHIPPED_WEIGHTS

    # The paper's size and the retraining candidates' narrower ones (README, retraining).
    configs = {"paper": learned.NetworkConfig(), "narrow": PRESETS["narrow"]().network,
               "fast_rank": PRESETS["fast_rank"]().network}
    if SHIPPED_WEIGHTS.is_file():
        configs["shipped"] = learned.load_weights(SHIPPED_WEIGHTS).net.config
    entry = {"threads": torch.get_num_threads(), "points": POINTS,
             "auto_precision": learned.resolve_precision("auto", "cpu"),
             "matmul_gflops": {"fp32": _matmul_gflops(torch.float32),
                               "bf16": _matmul_gflops(torch.bfloat16)}}
    for name, config in configs.items():
        entry[name] = {"width": config.width, "feedforward": config.feedforward,
                       "views_encoder": config.views_encoder}
        for views_per_point in VIEW_COUNTS:
            entry[name][f"K{views_per_point}"] = _measure(config, views_per_point, rng)
    if "shipped" in configs:
        entry["shipped"]["training_K30"] = {
            precision: _measure_training(configs["shipped"], 30, precision == "bf16")
            for precision in ("fp32", "bf16")}
        entry["learned_images_K30"] = _measure_images(rng)
        # What recon_predictor serves by default here (precision auto) against smith at K = 30.
        entry["served_over_smith_K30"] = entry["shipped"]["K30"][f"{entry['auto_precision']}_over_smith"]
    results["learned_predictor"] = entry


if __name__ == "__main__":
    measured: dict = {}
    run(measured)
    print(json.dumps(measured, indent=1))
