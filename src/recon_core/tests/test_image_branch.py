"""The image branch (prediction/image_branch.py, learning/train_images.py) on a rendered
pre-flight: pixel conventions, exact correspondences, the pretraining signal, the tokens, the
branch's start and padding, its weights file, and serving through the prediction engine."""

import json

import cv2
import numpy as np
import pytest
import torch

from recon_core.errors import PredictionError, PredictionErrorCode
from recon_core.geometry.camera import CameraModel
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.views_io import save_views
from recon_core.geometry.visibility import RayCaster, VisibilityConfig, compute_visibility
from recon_core.learning import train_images as ti
from recon_core.prediction import image_branch as ib
from recon_core.prediction.features import point_view_features
from recon_core.prediction.learned import LearnedModelError
from recon_core.prediction.models import SHIPPED_WEIGHTS
from recon_core.prediction.predictors import PredictionEngine, PredictorOptions
from recon_core.sim.render import Renderer
from recon_core.sim.scenes import generate_scene
from recon_core.sim.trajectories import TrajectorySpec, make_trajectory

CAMERA = CameraModel.from_hfov(160, 120, 70.0)
PREFLIGHT = TrajectorySpec("preflight", "oblique", altitude=60.0, front_overlap=0.6,
                           side_overlap=0.6, margin_m=5.0)


@pytest.fixture(scope="module")
def preflight():
    """A 60 m residential scene, its rendered pre-flight (images and z-depths at the true
    poses) and sample points on the scene itself."""
    scene = generate_scene("residential", 0, size_m=60.0)
    views = make_trajectory(scene, CAMERA, PREFLIGHT)
    renderer = Renderer(scene)
    renders = [renderer.render(p, r, CAMERA) for p, r in zip(views.positions, views.rotations)]
    samples = sample_surface(scene.mesh, 3.0, seed=0)
    return scene, views, [r.image for r in renders], [r.depth for r in renders], samples


def test_maps_are_sampled_at_the_camera_models_pixel_coordinates():
    # A map whose two channels hold each cell centre's pixel coordinates (u, v): bilinear
    # sampling of a linear function returns it exactly, so any half-cell shift shows.
    width, height, h, w = 64, 48, 12, 16
    u = (np.arange(w) + 0.5) * width / w
    v = (np.arange(h) + 0.5) * height / h
    maps = torch.from_numpy(np.stack([np.tile(u, (h, 1)), np.tile(v[:, None], (1, w))])[None]).float()
    uv = np.array([[10.0, 9.0], [33.3, 20.1], [50.0, 40.0]])
    sampled = ib.sample_maps(maps, np.zeros(3, int), uv, width, height).numpy()
    np.testing.assert_allclose(sampled, uv, atol=1e-4)
    differentiable = ib.sample_maps_differentiable(maps, torch.from_numpy(uv)[None], width, height)
    np.testing.assert_allclose(differentiable[0].numpy(), uv, atol=1e-4)


def test_correspondences_land_on_one_surface_point(preflight):
    _, views, _, depths, _ = preflight
    scene = ti.preflight_scene([None] * len(views), depths, views)
    assert len(scene.pairs) > len(views)  # the pre-flight overlaps
    i, j = scene.pairs[len(scene.pairs) // 2]
    uv_i, uv_j = ti.correspondences(views, depths, i, j, 200, np.random.default_rng(1))
    assert len(uv_i) > 50

    def world(k, uv):  # back-project with the image's own depth, at the nearest pixel
        z = depths[k][uv[:, 1].astype(int).clip(0, CAMERA.height - 1),
                      uv[:, 0].astype(int).clip(0, CAMERA.width - 1)]
        rays = np.stack([(uv[:, 0] - CAMERA.cx) / CAMERA.fx, (uv[:, 1] - CAMERA.cy) / CAMERA.fy,
                         np.ones(len(uv))], axis=1)
        return (rays * z[:, None]) @ views.rotations[k].T + views.positions[k]

    # In pixels of image j: its side is looked up at the nearest pixel, so up to about half a
    # pixel's footprint apart on slanted surfaces.
    points_i, points_j = world(i, uv_i), world(j, uv_j)
    footprint = np.linalg.norm(points_j - views.positions[j], axis=1) / CAMERA.fx
    gap = np.linalg.norm(points_i - points_j, axis=1) / footprint
    assert np.median(gap) < 0.5 and np.percentile(gap, 90) < 1.5, np.percentile(gap, [50, 90])


@pytest.mark.slow
def test_pretraining_on_correspondences_learns_to_match(preflight):
    # 150 steps on 160 x 120 images raised top-1 matching from 0.105 to 0.195 when written
    # (0.249 after 300); the margin asked here is half of that.
    _, views, images, depths, _ = preflight
    scene = ti.preflight_scene(images, depths, views)
    config = ti.ImageTrainConfig(pretrain_steps=150, pretrain_pixels=96, pretrain_pairs=2)
    torch.manual_seed(0)
    net = ib.ImageFeatureNet()
    before = ti.matching_accuracy(net, scene, 12, 96, seed=3)
    history = ti.fit_features(net, [scene], config)
    after = ti.matching_accuracy(net, scene, 12, 96, seed=3)
    assert len(history) == 150
    assert after > before + 0.05, (before, after)


def test_tokens_are_the_sampled_features_their_consistency_and_the_pose(preflight):
    scene, views, _, _, samples = preflight
    visibility = compute_visibility(samples.positions, samples.normals, views, RayCaster(scene.mesh),
                                    VisibilityConfig(max_range=250.0))
    maps = torch.nn.functional.normalize(torch.randn(len(views), 32, 30, 40), dim=1)
    tokens = ib.preflight_tokens(maps, views, samples.positions, samples.normals, visibility, 4)
    counts = np.diff(tokens.indptr)
    np.testing.assert_array_equal(counts, np.minimum(visibility.counts(), 4))
    assert counts.max() == 4 and (visibility.counts() > 4).any()
    every = ib.preflight_tokens(maps, views, samples.positions, samples.normals, visibility, 100)
    point = int(np.argmax(visibility.counts() >= 2))
    seen_by = visibility.views_of(point)  # under the cap of 100, all of them, in flight order
    rows = every.tokens[every.indptr[point]:every.indptr[point + 1]]
    geometry = point_view_features(samples.positions, samples.normals, views,
                                   np.full(len(seen_by), point), seen_by)
    np.testing.assert_allclose(rows[:, 34:], geometry, atol=1e-6)
    mean = rows[:, :32].mean(axis=0)
    np.testing.assert_allclose(rows[:, 32], rows[:, :32] @ (mean / np.linalg.norm(mean)), atol=1e-5)
    # Random maps: neighbouring cells are unrelated, so every sample is distinctive. One
    # feature everywhere: every sample of a point agrees (consistency 1) and none is.
    assert every.tokens[:, 33].mean() > 0.8
    constant = torch.nn.functional.normalize(torch.ones(len(views), 32, 30, 40), dim=1)
    flat = ib.preflight_tokens(constant, views, samples.positions, samples.normals, visibility, 4)
    np.testing.assert_allclose(flat.tokens[:, 32], 1.0, atol=1e-5)
    np.testing.assert_allclose(flat.tokens[:, 33], 0.0, atol=1e-5)
    # The feature columns are sampled in the right image at the right pixel: maps whose
    # channels hold each cell centre's pixel (u, v) and the image's index return, for every
    # token, the image it names and the point's pinhole projection into it, worked here.
    count, h, w = len(views), maps.shape[2], maps.shape[3]
    coordinates = np.zeros((count, 32, h, w), np.float32)
    coordinates[:, 0] = (np.arange(w) + 0.5) * CAMERA.width / w
    coordinates[:, 1] = ((np.arange(h) + 0.5) * CAMERA.height / h)[:, None]
    coordinates[:, 2] = np.arange(count)[:, None, None]
    located = ib.preflight_tokens(torch.from_numpy(coordinates), views, samples.positions,
                                  samples.normals, visibility, 100)
    pair_points = np.repeat(np.arange(len(samples)), np.diff(located.indptr))
    pair_views = np.concatenate([visibility.views_of(p) for p in range(len(samples))])
    camera = np.einsum("pji,pj->pi", views.rotations[pair_views],
                       samples.positions[pair_points] - views.positions[pair_views])
    u = CAMERA.fx * camera[:, 0] / camera[:, 2] + CAMERA.cx
    v = CAMERA.fy * camera[:, 1] / camera[:, 2] + CAMERA.cy
    # Bilinear sampling of a linear map is exact away from the outer half-cell.
    inner = (u > 4) & (u < CAMERA.width - 4) & (v > 4) & (v < CAMERA.height - 4)
    assert inner.mean() > 0.8
    np.testing.assert_allclose(located.tokens[:, 2], pair_views, atol=1e-4)
    np.testing.assert_allclose(located.tokens[inner, 0], u[inner], atol=1e-3)
    np.testing.assert_allclose(located.tokens[inner, 1], v[inner], atol=1e-3)


def _random_branch(seed: int) -> ib.ImageBranch:
    torch.manual_seed(seed)
    branch = ib.ImageBranch(ib.ImageBranchConfig(width=32, spatial_width=128, feedforward=64))
    torch.nn.init.normal_(branch.head[-1].weight, std=0.5)
    return branch.eval()


def test_the_branch_starts_at_the_spatial_prediction_and_ignores_padding():
    fresh = ib.ImageBranch(ib.ImageBranchConfig(width=32, spatial_width=128, feedforward=64)).eval()
    spatial = torch.randn(5, 128)
    tokens = torch.randn(5, 3, ib.TOKEN_DIM)
    valid = torch.tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0], [0, 0, 0], [1, 1, 0]], dtype=torch.bool)
    assert torch.count_nonzero(fresh(spatial, tokens, valid)) == 0  # zero head: the spatial logit
    branch = _random_branch(1)
    out = branch(spatial, tokens, valid)
    assert torch.isfinite(out).all() and out.abs().max() > 0  # also the point no image sees
    padded = torch.cat([tokens, torch.randn(5, 2, ib.TOKEN_DIM) * 100], dim=1)
    wider = torch.cat([valid, torch.zeros(5, 2, dtype=torch.bool)], dim=1)
    torch.testing.assert_close(branch(spatial, padded, wider), out, atol=1e-5, rtol=1e-5)
    changed = tokens.clone()
    changed[1, 0] += 1.0
    assert not torch.allclose(branch(spatial, changed, valid)[1], out[1])
    invariant = ib.ImageBranch(ib.ImageBranchConfig(width=32, feedforward=64,
                                                    token_columns="invariant")).eval()
    torch.nn.init.normal_(invariant.head[-1].weight, std=0.5)
    appearance = tokens.clone()
    appearance[..., :32] = torch.randn(5, 3, 32)  # only the raw features change
    torch.testing.assert_close(invariant(spatial, appearance, valid), invariant(spatial, tokens, valid))


def _write_image_weights(path, seed: int = 1):
    ib.save_image_weights(path, SHIPPED_WEIGHTS, ib.ImageFeatureNet(), _random_branch(seed),
                          {"preflight_max_range": 250.0})


def test_image_weights_round_trip_and_bad_files(tmp_path):
    path = tmp_path / "learned_images.pt"
    _write_image_weights(path)
    model = ib.load_image_weights(path)
    assert model.branch.config.width == 32 and model.preflight_max_range == 250.0
    torch.testing.assert_close(model.branch.head[-1].weight, _random_branch(1).head[-1].weight)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(LearnedModelError, match="truncated"):
        ib.load_image_weights(truncated)
    with pytest.raises(LearnedModelError, match="not a recon_core.learned_images"):
        ib.load_image_weights(SHIPPED_WEIGHTS)  # a spatial-only file
    payload = torch.load(path, weights_only=True)
    payload["image_branch"]["config"]["width"] = 48
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(LearnedModelError, match="usable image branch"):
        ib.load_image_weights(tmp_path / "mismatch.pt")
    payload = torch.load(path, weights_only=True)
    payload["image_branch"]["config"]["token_columns"] = "some"
    torch.save(payload, tmp_path / "columns.pt")
    with pytest.raises(LearnedModelError, match="token_columns must be one of"):
        ib.load_image_weights(tmp_path / "columns.pt")
    payload = torch.load(path, weights_only=True)
    payload["image_branch"]["state_dict"]["head.0.weight"][0, 0] = float("nan")
    torch.save(payload, tmp_path / "diverged.pt")
    with pytest.raises(LearnedModelError, match="1 tensors hold NaN or inf .first: head.0.weight"):
        ib.load_image_weights(tmp_path / "diverged.pt")
    # Served: a file it cannot use, or a server set to predict accuracy, is MODEL_UNAVAILABLE.
    from recon_core.prediction.predictors import make_predictor

    for options, words in ((PredictorOptions(image_weights=str(truncated)), "truncated"),
                           (PredictorOptions(image_weights=str(path), target="accuracy"),
                            "completeness only")):
        with pytest.raises(PredictionError) as caught:
            make_predictor("learned_images", options)
        assert caught.value.code == PredictionErrorCode.MODEL_UNAVAILABLE, caught.value.message
        assert words in caught.value.message


def test_tokens_made_in_chunks_are_the_tokens_made_at_once(tmp_path, preflight, monkeypatch):
    scene, views, images, _, samples = preflight
    _write_image_weights(tmp_path / "learned_images.pt")
    model = ib.load_image_weights(tmp_path / "learned_images.pt")
    maps, caster = ib.feature_maps(model.features, images), RayCaster(scene.mesh)
    at_once = ib.TokenCache().tokens(model, samples.positions, samples.normals, views, maps, caster)
    monkeypatch.setattr(ib.TokenCache, "CHUNK_POINTS", 7)
    chunked = ib.TokenCache().tokens(model, samples.positions, samples.normals, views, maps, caster)
    assert len(samples) > 10 * 7 and len(at_once.tokens) > len(samples)  # many chunks, real tokens
    np.testing.assert_array_equal(chunked.indptr, at_once.indptr)
    np.testing.assert_array_equal(chunked.tokens, at_once.tokens)


def test_a_preflight_folder_loads_and_a_missing_image_is_named(tmp_path, preflight):
    _, views, images, _, _ = preflight
    (tmp_path / "images").mkdir()
    save_views(tmp_path / "recorded.json", views.subset(np.arange(3)))
    for k in range(3):
        cv2.imwrite(str(tmp_path / "images" / f"{k:05d}.png"), images[k][..., ::-1])
    loaded = ib.load_preflight_dir(tmp_path)
    assert len(loaded.images) == 3
    np.testing.assert_array_equal(loaded.images[1], images[1])
    watcher = ib.PreflightWatcher(tmp_path)
    assert len(watcher.poll().images) == 3 and watcher.poll() is None  # unchanged: nothing new
    save_views(tmp_path / "recorded.json.new", views.subset(np.arange(2)))
    (tmp_path / "recorded.json.new").replace(tmp_path / "recorded.json")  # rewritten, as a build does
    assert len(watcher.poll().images) == 2
    assert ib.PreflightWatcher(tmp_path / "not_yet").poll() is None
    (tmp_path / "images" / "00001.png").unlink()
    with pytest.raises(ValueError, match="00001.png"):
        ib.load_preflight_dir(tmp_path)


def test_the_engine_serves_use_images_with_preflight_images(tmp_path, preflight):
    scene, views, images, _, samples = preflight
    weights = tmp_path / "learned_images.pt"
    _write_image_weights(weights)
    engine = PredictionEngine(scene.mesh, samples, options=PredictorOptions(image_weights=str(weights)))
    flight = views.subset(np.arange(0, len(views), 2))
    with pytest.raises(PredictionError) as refused:
        engine.predict("learned", None, None, flight, use_images=True)
    assert refused.value.code == PredictionErrorCode.MODEL_UNAVAILABLE  # no pre-flight yet
    engine.set_preflight(ib.PreflightImages(views, images))
    with pytest.raises(PredictionError) as heuristic:
        engine.predict("smith", None, None, flight, use_images=True)
    assert heuristic.value.code == PredictionErrorCode.INVALID_REQUEST
    with_images = engine.predict("learned", None, None, flight, use_images=True)
    without = engine.predict("learned", None, None, flight)
    assert with_images.predictor == "learned_images" and without.predictor == "learned"
    values = with_images.values
    assert values.shape == without.values.shape and np.all((values >= 0) & (values <= 1))
    assert np.abs(values - without.values).max() > 0.01  # the branch changed them
    again = engine.predict("learned_images", None, None, flight)
    np.testing.assert_allclose(again.values, values)


def test_learned_images_answers_zero_below_the_views_the_chain_reconstructs(tmp_path, preflight):
    """A spatial network with min_views 3 floors learned_images too; the same network with 0
    answers those points from the branch (so the zeros are the floor's, not the network's)."""
    scene, views, images, _, samples = preflight
    payload = torch.load(SHIPPED_WEIGHTS, weights_only=True)
    floored_spatial = tmp_path / "floored.pt"
    torch.save(payload | {"network": payload["network"] | {"min_views": 3}}, floored_spatial)
    flight = views.subset(np.arange(0, len(views), 2))
    answers = {}
    for name, spatial in (("network", SHIPPED_WEIGHTS), ("floored", floored_spatial)):
        weights = tmp_path / f"{name}_images.pt"
        torch.manual_seed(0)  # the same feature network in both
        ib.save_image_weights(weights, spatial, ib.ImageFeatureNet(), _random_branch(1),
                              {"preflight_max_range": 250.0})
        engine = PredictionEngine(scene.mesh, samples, options=PredictorOptions(
            weights=str(spatial), image_weights=str(weights)))
        engine.set_preflight(ib.PreflightImages(views, images))
        answers[name] = engine.predict("learned_images", None, None, flight)
    counts = answers["network"].visible_views
    few, enough = (counts > 0) & (counts < 3), counts >= 3
    assert few.any() and enough.any()
    assert np.all(answers["network"].values[few] > 0) and np.all(answers["floored"].values[few] == 0)
    np.testing.assert_allclose(answers["floored"].values[enough], answers["network"].values[enough],
                               rtol=1e-5)


def test_a_planner_evaluates_learned_images_incrementally(tmp_path, preflight):
    from recon_core.errors import PlanningError
    from recon_core.planning.evaluation import Pose
    from recon_core.planning.pipeline import PlanningContext

    scene, views, images, _, samples = preflight
    weights = tmp_path / "learned_images.pt"
    _write_image_weights(weights)
    options = PredictorOptions(image_weights=str(weights))
    with pytest.raises(PlanningError, match="pre-flight images"):
        PlanningContext(scene.mesh, samples, options=options).evaluator("learned_images", CAMERA)
    context = PlanningContext(scene.mesh, samples, options=options,
                              preflight=ib.PreflightImages(views, images))
    evaluator = context.evaluator("learned_images", CAMERA)
    poses = [Pose(p, r) for p, r in zip(views.positions[::3], views.rotations[::3])]
    slots = evaluator.add(poses[:8])
    np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), atol=1e-5)
    evaluator.remove([slots[2]])
    evaluator.add(poses[8:10])
    np.testing.assert_allclose(evaluator.values, evaluator.from_scratch(), atol=1e-5)
    spatial = PlanningContext(scene.mesh, samples).evaluator("learned", CAMERA)
    spatial.add(poses[:8])
    spatial.remove([slots[2]])
    spatial.add(poses[8:10])
    np.testing.assert_allclose(spatial.values, spatial.from_scratch(), atol=1e-5)
    assert np.abs(evaluator.values - spatial.values).max() > 0.01  # the images count


def test_maps_over_the_memory_limit_are_too_large_for_the_service_and_a_planner(
        tmp_path, preflight, monkeypatch):
    """The pre-flight maps' memory guard answers TOO_LARGE; inside a planner, the error is the
    plan's PREDICTOR_FAILED with the reason, not an internal error."""
    from recon_core.errors import PlanningError, PlanningErrorCode
    from recon_core.planning import PlanRequest, plan_acquisition
    from recon_core.planning.constraints import FlightConstraints
    from recon_core.planning.pipeline import PlanningContext
    from recon_core.prediction import predictors

    scene, views, images, _, samples = preflight
    weights = tmp_path / "learned_images.pt"
    _write_image_weights(weights)
    held = ib.feature_map_bytes(len(images), CAMERA.width, CAMERA.height)
    monkeypatch.setattr(predictors, "MAX_FEATURE_MAP_BYTES", held - 1)
    context = PlanningContext(scene.mesh, samples, options=PredictorOptions(image_weights=str(weights)),
                              preflight=ib.PreflightImages(views, images))
    flight = views.subset(np.arange(0, len(views), 2))
    visibility = compute_visibility(samples.positions, samples.normals, flight, context.caster)
    with pytest.raises(PredictionError) as caught:
        context.predictor("learned_images").predict(samples.positions, samples.normals, flight,
                                                    visibility)
    assert caught.value.code == PredictionErrorCode.TOO_LARGE and "GiB" in caught.value.message
    request = PlanRequest(camera=CAMERA, planner="zhou2020", predictor="learned_images",
                          constraints=FlightConstraints(min_altitude=5.0, max_altitude=80.0),
                          parameters={"init_spacing": 10.0})
    with pytest.raises(PlanningError) as planned:
        plan_acquisition(context, request)
    assert planned.value.code == PlanningErrorCode.PREDICTOR_FAILED
    assert "TOO_LARGE" in planned.value.message
    monkeypatch.setattr(predictors, "MAX_FEATURE_MAP_BYTES", held)  # at the limit: answered
    assert np.isfinite(context.predictor("learned_images").predict(
        samples.positions, samples.normals, flight, visibility)).all()


def test_photos_appended_to_the_preflight_get_maps_of_their_own_only(tmp_path, preflight):
    """A re-plan joins in-flight photos to the pre-flight images: the predictor (shared by the
    re-plan's context) computes feature maps for the new photos alone, and predicts what a
    fresh predictor does on the joined set."""
    import dataclasses

    from recon_core.planning.pipeline import PlanningContext

    scene, views, images, _, samples = preflight
    weights = tmp_path / "learned_images.pt"
    _write_image_weights(weights)
    first = ib.PreflightImages(views.subset(np.arange(len(views) - 3)), images[:-3])
    joined = ib.PreflightImages(views, images[:-3] + [image.copy() for image in images[-3:]])
    context = PlanningContext(scene.mesh, samples, preflight=first,
                              options=PredictorOptions(image_weights=str(weights)))
    flight = views.subset(np.arange(0, len(views), 2))
    visibility = compute_visibility(samples.positions, samples.normals, flight, context.caster)

    def predict(ctx):
        return ctx.predictor("learned_images").predict(samples.positions, samples.normals, flight,
                                                      visibility)

    predict(context)
    mapped = []
    model = context.loaded["learned_images"].model
    hook = model.features.register_forward_hook(lambda _m, inputs, _o: mapped.append(len(inputs[0])))
    replanning = dataclasses.replace(context, preflight=joined)
    values = predict(replanning)
    hook.remove()
    assert sum(mapped) == 3  # the three appended photos, not the whole set again
    fresh = PlanningContext(scene.mesh, samples, context.safety, preflight=joined,
                            options=PredictorOptions(image_weights=str(weights)))
    np.testing.assert_allclose(values, predict(fresh), atol=1e-5)
    assert np.abs(values - predict(context)).max() > 1e-4  # the photos changed the prediction


def test_the_evaluation_refuses_an_image_branch_on_another_spatial_network(tmp_path):
    """learned and learned_images must share their spatial network, or the eval's increase
    of one over the other compares two networks."""
    from recon_core.learning.evaluate import evaluate_predictor
    from recon_core.prediction import learned

    _write_image_weights(tmp_path / "learned_images.pt")  # on the shipped spatial network
    scales = learned.load_weights(SHIPPED_WEIGHTS).scales
    torch.manual_seed(3)
    learned.save_weights(tmp_path / "other.pt", learned.SpatialNet(learned.NetworkConfig(width=32,
                                                                                        feedforward=64)),
                         scales)
    with pytest.raises(ValueError, match="trained on another spatial network"):
        evaluate_predictor(tmp_path / "no_dataset_needed", tmp_path / "other.pt",
                           image_weights=tmp_path / "learned_images.pt")


def test_image_configs_merge_nested_fields_and_name_unknown_ones(tmp_path):
    from recon_core.learning.config import load_config

    (tmp_path / "partial.json").write_text(json.dumps({"preset": "images_tiny",
                                                       "branch": {"max_views": 8}}))
    config = load_config(str(tmp_path / "partial.json"))
    assert config.branch.max_views == 8 and config.branch.width == 64  # the preset's width stays
    (tmp_path / "typo.json").write_text(json.dumps({"preset": "images_tiny", "branch": {"widht": 8}}))
    with pytest.raises(ValueError, match="unknown image-branch fields \\['widht'\\]"):
        load_config(str(tmp_path / "typo.json"))


def test_the_branch_refuses_a_spatial_network_without_a_completeness_logit(tmp_path):
    payload = torch.load(SHIPPED_WEIGHTS, weights_only=True)
    payload["target_scales"]["completeness"] = {"transform": "identity", "mean": 0.5, "std": 0.3}
    torch.save(payload, tmp_path / "l1.pt")
    ib.save_image_weights(tmp_path / "images.pt", tmp_path / "l1.pt", ib.ImageFeatureNet(),
                          _random_branch(1), {})
    with pytest.raises(LearnedModelError, match="not a logit"):
        ib.load_image_weights(tmp_path / "images.pt")
