"""The learned predictor's network, view cap, weights file and serving path."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import touching_houses_on_terrain, views_on_arc

from recon_core.errors import PredictionError
from recon_core.errors import PredictionErrorCode as Code
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.visibility import RayCaster, compute_visibility
from recon_core.prediction import learned
from recon_core.prediction.features import NUM_FEATURES
from recon_core.prediction.predictors import (
    SERVED_TARGETS,
    PredictionEngine,
    PredictorOptions,
    make_predictor,
)

SMALL = learned.NetworkConfig(width=32, feedforward=64, max_views=8)
SCALES = {"accuracy": learned.TargetScale("log", 3.0, 1.0),
          "completeness": learned.TargetScale("identity", 0.5, 0.3)}


def small_net(seed=0, config=SMALL):
    torch.manual_seed(seed)
    return learned.SpatialNet(config).eval()


@pytest.mark.parametrize("views_encoder", [True, False])
def test_padding_and_view_order_do_not_change_the_output(views_encoder):
    net = small_net(config=dataclasses.replace(SMALL, views_encoder=views_encoder))
    assert (net.views_encoder is not None) == views_encoder
    features = torch.randn(3, 5, NUM_FEATURES)
    valid = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [0, 0, 0, 0, 0]], dtype=torch.bool)
    with torch.no_grad():
        out = net(features, valid)
        padded = torch.cat([features, torch.randn(3, 3, NUM_FEATURES)], dim=1)
        out_padded = net(padded, torch.cat([valid, torch.zeros(3, 3, dtype=torch.bool)], 1))
        shuffled = net(features[:, [4, 2, 0, 3, 1]], valid[:, [4, 2, 0, 3, 1]])
        garbage_in_padding = features.clone()
        garbage_in_padding[1, 2:] = 1e3
        out_garbage = net(garbage_in_padding, valid)
    assert out.shape == (3, len(learned.TARGETS)) and torch.all(torch.isfinite(out))
    torch.testing.assert_close(out_padded, out, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(shuffled[0], out[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_garbage, out, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[0], out[1])  # the views do matter


def test_an_encoder_asked_for_its_first_slots_alone_gives_their_full_outputs():
    """The token encoder computes its token's output alone: the same as the first slots of
    the whole layer's output, padding included, and the gradients that reach the weights
    through them are the same too."""
    torch.manual_seed(1)
    layer = learned.EncoderLayer(32, 2, 64, dropout=0.0)
    x = torch.randn(4, 7, 32)
    valid = torch.ones(4, 7, dtype=torch.bool)
    valid[1, 3:] = valid[3, 1:] = False
    bias = learned._key_bias(valid, torch.float32)
    for queries in (1, 2):
        full, partial = layer(x, bias), layer(x, bias, queries=queries)
        assert partial.shape == (4, queries, 32)
        torch.testing.assert_close(partial, full[:, :queries], atol=1e-5, rtol=1e-5)
    grads = []
    for out in (layer(x, bias)[:, 0], layer(x, bias, queries=1)[:, 0]):
        layer.zero_grad()
        out.square().sum().backward()
        grads.append([p.grad.clone() for p in layer.parameters()])
    for full, partial in zip(*grads):
        torch.testing.assert_close(partial, full, atol=1e-5, rtol=1e-4)


def test_more_slots_than_the_cap_is_an_error_and_view_slots_subsample():
    with pytest.raises(ValueError, match="cap of 8"):
        small_net()(torch.zeros(1, 9, NUM_FEATURES), torch.ones(1, 9, dtype=torch.bool))
    indptr = np.array([0, 3, 3, 23])  # 3 views, none, 20 views
    index, valid = learned.view_slots(indptr, 8)
    assert index.shape == (3, 8)
    assert valid.sum(axis=1).tolist() == [3, 0, 8]
    np.testing.assert_array_equal(index[0, :3], [0, 1, 2])
    kept = index[2][valid[2]]
    assert len(set(kept)) == 8 and kept.min() == 3 and kept.max() >= 20  # spread over all 20


def test_weights_round_trip_and_bad_files(tmp_path):
    net = small_net()
    path = tmp_path / "w.pt"
    learned.save_weights(path, net, SCALES, {"note": "test"})
    model = learned.load_weights(path)
    features, valid = torch.randn(4, 6, NUM_FEATURES), torch.ones(4, 6, dtype=torch.bool)
    with torch.no_grad():
        torch.testing.assert_close(model.net(features, valid), net(features, valid))
    lighter = small_net(config=dataclasses.replace(SMALL, views_encoder=False))
    learned.save_weights(tmp_path / "lighter.pt", lighter, SCALES)
    with torch.no_grad():
        torch.testing.assert_close(learned.load_weights(tmp_path / "lighter.pt").net(features, valid),
                                   lighter(features, valid))
    assert model.scales["accuracy"] == SCALES["accuracy"] and model.training == {"note": "test"}

    with pytest.raises(learned.LearnedModelError, match="does not exist"):
        learned.load_weights(tmp_path / "missing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(learned.LearnedModelError, match="truncated"):
        learned.load_weights(truncated)
    payload = torch.load(path, weights_only=True)
    for change, message in ((dict(feature_version=1), "feature version 1"),
                            (dict(format_version=99), "weights format 99"),
                            (dict(format="other"), "not a recon_core.learned")):
        torch.save(payload | change, tmp_path / "changed.pt")
        with pytest.raises(learned.LearnedModelError, match=message):
            learned.load_weights(tmp_path / "changed.pt")
    network = payload["network"]
    for change, message in ((dict(max_views=0), "max_views must be >= 1"),
                            (dict(heads=network["width"] + 1), "not a multiple of heads"),
                            (dict(num_features=NUM_FEATURES + 1), "but this code computes"),
                            (dict(dropout=1.5), "outside"),
                            (dict(min_views=-1), "min_views -1 is outside"),
                            (dict(min_views=network["max_views"] + 1), "is outside .0, max_views")):
        torch.save(payload | {"network": network | change}, tmp_path / "bad_network.pt")
        with pytest.raises(learned.LearnedModelError, match=message):
            learned.load_weights(tmp_path / "bad_network.pt")
    renamed = payload | {"feature_names": list(reversed(payload["feature_names"]))}
    torch.save(renamed, tmp_path / "renamed.pt")
    with pytest.raises(learned.LearnedModelError, match="but this code computes"):
        learned.load_weights(tmp_path / "renamed.pt")
    scales = payload["target_scales"]
    for change, message in ((dict(transform="sqrt"), "transform 'sqrt'"),
                            (dict(std=0.0), "the std positive"),
                            (dict(mean=float("nan")), "must be finite")):
        bad_scales = scales | {"accuracy": scales["accuracy"] | change}
        torch.save(payload | {"target_scales": bad_scales}, tmp_path / "bad_scale.pt")
        with pytest.raises(learned.LearnedModelError, match=message):
            learned.load_weights(tmp_path / "bad_scale.pt")
    diverged = {**payload, "state_dict": dict(payload["state_dict"])}
    name = next(iter(diverged["state_dict"]))
    diverged["state_dict"][name] = torch.full_like(diverged["state_dict"][name], float("inf"))
    torch.save(diverged, tmp_path / "diverged.pt")
    with pytest.raises(learned.LearnedModelError, match=f"hold NaN or inf .first: {name}"):
        learned.load_weights(tmp_path / "diverged.pt")


def test_devices_are_checked_where_they_are_named():
    assert learned.resolve_device("cpu") == "cpu"
    assert learned.resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cuda:", "cuda:x"):
        with pytest.raises(ValueError, match="auto, cpu, cuda or cuda:N"):
            learned.resolve_device(bad)
    # A GPU this machine lacks: said so, not reported later as an unreadable weights file.
    with pytest.raises(ValueError, match="CUDA device"):
        learned.resolve_device(f"cuda:{torch.cuda.device_count()}")
    for bad in ("gpu", "cuda:", "cuda:x", ""):
        with pytest.raises(ValueError, match="device must be"):
            PredictorOptions(device=bad)
    with pytest.raises(PredictionError) as error:
        make_predictor("learned", PredictorOptions(device=f"cuda:{torch.cuda.device_count()}"))
    assert error.value.code == Code.MODEL_UNAVAILABLE and "CUDA device" in error.value.message


def test_target_scales_decode_what_they_encode():
    values = np.array([5.0, 50.0, 500.0])
    np.testing.assert_allclose(SCALES["accuracy"].decode(SCALES["accuracy"].encode(values)), values)
    assert SCALES["completeness"].decode(np.array([10.0]))[0] == 1.0  # a fraction stays in [0, 1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    path = tmp_path_factory.mktemp("learned") / "w.pt"
    learned.save_weights(path, small_net(1), SCALES)
    mesh = touching_houses_on_terrain()
    samples = sample_surface(mesh, 3.0, seed=0)
    views = views_on_arc([0, 0, 5], 35.0, [-50, -30, -10, 10, 30, 50])
    views = views.subset(np.tile(np.arange(len(views)), 2))  # 12 views: some points over the cap
    return path, mesh, samples, views


def test_learned_is_served_in_chunks_with_the_same_values(served):
    path, mesh, samples, views = served
    results = [PredictionEngine(mesh, samples, options=PredictorOptions(
        weights=str(path), batch_size=batch, target=target)).predict("learned", None, None, views)
        for batch, target in ((7, "completeness"), (5000, "completeness"), (5000, "accuracy"))]
    np.testing.assert_allclose(results[0].values, results[1].values, rtol=1e-4, atol=1e-6)
    assert results[0].visible_views.max() > SMALL.max_views  # the cap was exercised
    # The target picks the network's output: in normalised units the served accuracy is not
    # the completeness column (the decoders clip and exponentiate, so ranges prove nothing).
    normalised = {t: SCALES[t].encode(r.values) for t, r in zip(("completeness", "accuracy"), results[1:])}
    assert np.ptp(normalised["accuracy"]) > 0
    assert not np.allclose(normalised["accuracy"], normalised["completeness"], atol=1e-3)


def test_learned_errors_are_codes(served, tmp_path):
    path, mesh, samples, views = served
    with pytest.raises(PredictionError) as error:
        make_predictor("learned", PredictorOptions(weights=str(tmp_path / "none.pt")))
    assert error.value.code == Code.MODEL_UNAVAILABLE and "does not exist" in error.value.message
    assert set(SERVED_TARGETS) == set(learned.TARGETS)
    for bad in (dict(precision="fp8"), dict(target="beauty"), dict(batch_size=0), dict(threads=-1)):
        with pytest.raises(ValueError, match=next(iter(bad))):  # where it is set, not per request
            PredictorOptions(weights=str(path), **bad)
    predictor = make_predictor("learned", PredictorOptions(weights=str(path)))
    visibility = compute_visibility(samples.positions, samples.normals, views, RayCaster(mesh))
    assert np.all(np.isfinite(predictor.predict(samples.positions, samples.normals, views,
                                                visibility)))
    points = samples.positions.copy()
    points[3, 0] = np.nan
    with pytest.raises(PredictionError) as error:
        predictor.predict(points, samples.normals, views, visibility)
    assert error.value.code == Code.INVALID_REQUEST


def test_points_seen_by_fewer_views_than_the_chain_reconstructs_are_answered_zero(served, tmp_path):
    """min_views 3 (the default) answers 0 below it and the network elsewhere; with 0 the
    network answers every point (accuracy R: exp of the output, never 0 by itself)."""
    from recon_core.photogrammetry.reconstruct import ReconstructionConfig

    # Two stereo pairs must agree on a dense point, and two pairs take three images.
    assert learned.MIN_RECONSTRUCTED_VIEWS == ReconstructionConfig().min_pairs_per_point + 1
    path, mesh, samples, views = served
    views = views.subset(np.arange(6))  # the fixture's views without their repeats
    visibility = compute_visibility(samples.positions, samples.normals, views, RayCaster(mesh))
    counts = visibility.counts()
    few, enough = (counts > 0) & (counts < 3), counts >= 3
    assert few.any() and enough.any()
    payload = torch.load(path, weights_only=True)
    assert payload["network"]["min_views"] == learned.MIN_RECONSTRUCTED_VIEWS
    unfloored = tmp_path / "unfloored.pt"
    torch.save(payload | {"network": payload["network"] | {"min_views": 0}}, unfloored)
    answers = {name: make_predictor("learned", PredictorOptions(weights=str(weights), target="accuracy"))
               .predict(samples.positions, samples.normals, views, visibility)
               for name, weights in (("floored", path), ("network", unfloored))}
    assert np.all(answers["floored"][few] == 0) and np.all(answers["network"][few] > 0)
    np.testing.assert_allclose(answers["floored"][enough], answers["network"][enough], rtol=1e-5)
    older = payload | {"format_version": 2, "network": {
        k: v for k, v in payload["network"].items() if k not in ("min_views", "views_encoder")}}
    torch.save(older, tmp_path / "older.pt")  # written before the fields existed
    config = learned.load_weights(tmp_path / "older.pt").net.config
    assert config.min_views == 0 and config.views_encoder


def test_validation_ranks_few_view_points_below_every_other_as_the_predictors_answer():
    logits = np.array([-4.0, 2.0, -9.0, 0.5, 3.0])  # normalised outputs: any sign
    counts = np.array([5, 2, 3, 0, 1])
    floored = learned.floored_logits(logits, counts, 3)
    np.testing.assert_array_equal(floored[[0, 2]], logits[[0, 2]])
    assert floored[1] == floored[3] == floored[4] < logits[[0, 2]].min()
    np.testing.assert_array_equal(learned.floored_logits(logits, counts, 0), logits)


def test_the_shipped_model_loads_and_rewards_more_and_better_spread_views():
    """A fresh clone predicts with the committed weights, no training step; and they behave
    like a completeness model: a ground patch seen by views from every side ranks above the
    same patch seen by one grazing view. (Accuracy has no label where one view sees a point,
    so it is not asked here.)"""
    from helpers import ground_plane, views_looking_at

    from recon_core.prediction.models import SHIPPED_WEIGHTS

    assert SHIPPED_WEIGHTS.is_file(), "prediction/models/learned.pt is not committed"
    model = learned.load_weights(SHIPPED_WEIGHTS)
    assert model.training["train_scenes"] and "industrial_0" not in model.training["train_scenes"]
    plane = ground_plane(60.0)
    samples = sample_surface(plane, 3.0, seed=0)
    ring = [[30.0 * np.cos(a), 30.0 * np.sin(a), 50.0] for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)]
    flights = {"one grazing view": views_looking_at([[0.0, 80.0, 25.0]], [0.0, 0.0, 0.0]),
               "sixteen around": views_looking_at(ring + [[0.0, 0.0, 55.0]], [0.0, 0.0, 0.0])}
    engine = PredictionEngine(plane, samples, options=PredictorOptions(target="completeness"))
    values = {}
    for name, views in flights.items():
        result = engine.predict("learned", None, None, views)
        values[name] = float(np.median(result.values[result.visible_views > 0]))
    # One view cannot triangulate, so its points are never complete; the ring's are. The
    # margin is not a calibration claim: the shipped model underrates points with 10-20 views
    # (README, "Learned predictor"), and it gives this ring 0.19.
    assert values["one grazing view"] < 0.05, values
    assert values["sixteen around"] > values["one grazing view"] + 0.1, values


REAL_SAMPLE = Path(__file__).parent / "data" / "sample_downtown_0_inter_oblique70.npz"
"""3,000 random seen points of a real sample file of the default dataset (downtown_0, Inter
proxy, the 230-view oblique flight; 24 views per point on average, up to 55): its points,
normals, views and visibility, as `recon sim generate` wrote them."""


def test_the_shipped_model_in_bf16_ranks_like_fp32_on_a_real_sample_file():
    """The issue's parity goal for bf16 inference, on the committed weights: Spearman >= 0.995
    between the fp32 and bf16 predictions of each output."""
    from recon_core.learning.tables import read_sample_file
    from recon_core.metrics import spearman
    from recon_core.prediction.models import SHIPPED_WEIGHTS

    sample = read_sample_file(REAL_SAMPLE.parent, {"file": REAL_SAMPLE.name})
    assert len(sample.points) == 3000 and sample.visibility.counts().min() >= 1
    outputs = {}
    for precision in ("fp32", "bf16"):
        net = learned.cast_for_precision(learned.load_weights(SHIPPED_WEIGHTS).net, precision)
        outputs[precision] = learned.predict_points(net, sample.points, sample.normals, sample.views,
                                                    sample.visibility, 512, "cpu")
    for column in range(len(learned.TARGETS)):
        assert np.std(outputs["fp32"][:, column]) > 0  # the points are told apart
        assert spearman(outputs["fp32"][:, column], outputs["bf16"][:, column]) >= 0.995
    assert not np.array_equal(outputs["fp32"], outputs["bf16"])  # bf16 really ran


def test_the_shipped_image_model_loads_and_holds_the_shipped_spatial_network():
    """A fresh clone can serve learned_images: its committed weights load, its feature network
    maps an image to 32 channels at a quarter of the size, and its spatial network is the
    shipped learned.pt (the two predictors agree where no pre-flight image helps)."""
    from recon_core.prediction.image_branch import IMAGE_FEATURE_CHANNELS, load_image_weights
    from recon_core.prediction.models import SHIPPED_IMAGE_WEIGHTS, SHIPPED_WEIGHTS

    model = load_image_weights(SHIPPED_IMAGE_WEIGHTS)
    with torch.no_grad():
        maps = model.features(torch.rand(1, 3, 240, 320, generator=torch.Generator().manual_seed(0)))
    assert maps.shape == (1, IMAGE_FEATURE_CHANNELS, 60, 80) and torch.isfinite(maps).all()
    shipped = learned.load_weights(SHIPPED_WEIGHTS).net.state_dict()
    held = model.spatial.net.state_dict()
    assert shipped.keys() == held.keys()
    assert all(torch.equal(shipped[name], held[name]) for name in shipped)


def test_a_named_training_preset_makes_the_shipped_models_settings():
    """`recon train --config NAME` retrains what ships (scripts/retrain names the presets): the
    shipped weights' recorded config is one preset's, up to where it ran (out, dataset,
    threads, device). Fails when a preset drifts from the committed model."""
    import dataclasses
    import json

    from recon_core.learning.config import PRESETS, TrainConfig, config_from_dict
    from recon_core.prediction.models import SHIPPED_WEIGHTS

    where_it_ran = ("out", "dataset", "threads", "device")
    recorded = json.loads(learned.load_weights(SHIPPED_WEIGHTS).training["config"])
    # Weights from before NetworkConfig.min_views answer every point from the network, and
    # every preset now floors: the one setting a retrain changes on purpose (README, retraining).
    floor_predates = "min_views" not in recorded.get("network", {})

    def settings(config):
        data = json.loads(json.dumps(dataclasses.asdict(config)))
        if floor_predates:
            data["network"].pop("min_views")
        return {k: v for k, v in data.items() if k not in where_it_ran}

    shipped = settings(config_from_dict(recorded))
    matching = [name for name, make in PRESETS.items()
                if isinstance(preset := make(), TrainConfig) and settings(preset) == shipped]
    assert matching, f"no preset has the shipped settings {shipped}"


@pytest.mark.parametrize("flags, fast", [
    ("fpu sse2 avx2 avx512f avx512bw", False),  # AVX-512 without bf16: emulated, fp32 is faster
    ("fpu avx2 avx512f avx512_bf16 avx512_vnni", True),  # AMD Zen 4, Intel Cooper Lake
    ("fpu avx512f amx_bf16 amx_tile amx_int8", True),  # Intel Sapphire Rapids
])
def test_auto_precision_takes_bf16_where_the_cpu_has_native_bf16(flags, fast):
    cpuinfo = f"processor\t: 0\nmodel name\t: some cpu amx_bf16 avx512_bf16\nflags\t\t: {flags}\n"
    assert learned.cpu_has_fast_bf16(cpuinfo) is fast  # the model name's words do not count
    assert learned.cpu_has_fast_bf16(cpuinfo.replace("flags", "bugs")) is False


def test_the_evaluation_means_are_not_swamped_by_a_baseline_near_zero():
    from recon_core.learning.evaluate import _means

    def row(learned_rho, smith, count, images=None):
        return {"target": "accuracy", "spearman": {"learned": learned_rho, "learned_images": images,
                                                   "smith": smith, "visible_count": count}}

    means = _means([row(0.3, 1e-6, 0.1, 0.4), row(0.3, 0.2, float("nan"))])["accuracy"]
    assert means["spearman"]["learned"] == pytest.approx(0.3)
    # (0.3 + 0.1) / 2 = 0.2 over a mean |smith| of 0.1: 2.0, not the 1.5e5 of per-row ratios.
    assert means["increase_over_smith"]["absolute"] == pytest.approx(0.2, abs=1e-5)
    assert means["increase_over_smith"]["relative"] == pytest.approx(2.0, rel=1e-4)
    assert means["increase_over_visible_count"] == {"absolute": pytest.approx(0.2),
                                                    "relative": pytest.approx(2.0)}  # NaN row left out
    assert means["learned_images_rows"] == 1
    assert means["learned_images_increase"]["learned"]["absolute"] == pytest.approx(0.1)
    assert means["learned_images_increase"]["visible_count"]["relative"] == pytest.approx(3.0)


def test_a_range_beyond_the_trained_one_is_said_with_the_answer(served, tmp_path):
    """Distances are features: a request whose max_range lets in views farther than the
    dataset's range gets its values with a note saying so (the network never saw them)."""
    _, mesh, samples, views = served
    path = tmp_path / "ranged.pt"
    learned.save_weights(path, small_net(1), SCALES, {"max_range_m": 40.0})
    engine = PredictionEngine(mesh, samples, options=PredictorOptions(weights=str(path)))
    within = engine.predict("learned", None, None, views, max_range=40.0)
    beyond = engine.predict("learned", None, None, views, max_range=80.0)
    assert within.note == "" and "beyond the 40 m the network was trained at" in beyond.note
    assert engine.predict("smith", None, None, views, max_range=80.0).note == ""
