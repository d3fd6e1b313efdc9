"""`recon train` and `recon eval predictor` end to end on a small dataset written in the
simulation lab's sample-file format.

The scenes, proxies, views, visibility and Smith values are real; the labels are a noisy
monotone function of the Smith value (an untrained network ranks them near chance), so
learning them is what the assertions test.
"""

import dataclasses
import hashlib
import json

import numpy as np
import pytest
import trimesh
from helpers import touching_houses_on_terrain, views_on_arc

from recon_core.cli import main
from recon_core.geometry.sampling import sample_surface
from recon_core.geometry.visibility import RayCaster, VisibilityConfig, compute_visibility
from recon_core.learning.config import PRESETS, load_config
from recon_core.learning.tables import read_sample_file
from recon_core.learning.train import CHECKPOINT, CURVES_PNG, LOG_CSV, MODEL_CARD, WEIGHTS, train
from recon_core.metrics import spearman
from recon_core.prediction import learned
from recon_core.prediction.heuristics import smith_reconstructability

pytestmark = pytest.mark.slow
SCENES = ("houses_a", "houses_b", "houses_c")
TRAJECTORIES = {"near": (32.0, 0.0), "far": (48.0, 60.0)}


def write_dataset(out):
    rng = np.random.default_rng(0)
    entries = []
    for scene_index, scene in enumerate(SCENES):
        mesh = touching_houses_on_terrain()
        mesh.apply_transform(trimesh.transformations.rotation_matrix(0.7 * scene_index, [0, 0, 1]))
        samples = sample_surface(mesh, 3.5, seed=scene_index)
        caster = RayCaster(mesh)
        for trajectory, (distance, azimuth) in TRAJECTORIES.items():
            views = views_on_arc([0, 0, 5], distance, np.linspace(-60, 60, 9), azimuth)
            visibility = compute_visibility(samples.positions, samples.normals, views, caster,
                                            VisibilityConfig(max_range=100.0))
            smith = smith_reconstructability(samples.positions, samples.normals, views.positions,
                                             visibility)
            noisy = smith * rng.lognormal(0.0, 0.15, len(smith))
            accuracy = np.where(visibility.counts() >= 2, 5.0 + 20.0 * noisy, np.nan)
            completeness = 1.0 - np.exp(-noisy / max(np.median(smith), 1e-6))
            for level in ("fine", "inter", "box"):
                file = out / "samples" / f"{scene}__{level}__{trajectory}.npz"
                file.parent.mkdir(parents=True, exist_ok=True)
                camera = views.camera
                np.savez_compressed(
                    file, points=samples.positions, normals=samples.normals,
                    view_positions=views.positions, view_quaternions=views.quaternions,
                    camera=np.array([camera.width, camera.height, camera.fx, camera.fy,
                                     camera.cx, camera.cy]),
                    incidence_indptr=visibility.indptr, incidence_views=visibility.view_index,
                    accuracy_target=accuracy, completeness_target=completeness, smith=smith,
                    visible_count=visibility.counts(), image_paths=np.array([], dtype=str))
                entries.append({"file": str(file.relative_to(out)), "scene": scene,
                                "family": "houses", "level": level, "trajectory": trajectory,
                                "split": "test" if scene == SCENES[-1] else "train",
                                "sha256": hashlib.sha256(file.read_bytes()).hexdigest()})
    (out / "manifest.json").write_text(json.dumps({"samples": entries}))
    return entries


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    dataset = tmp_path_factory.mktemp("dataset")
    write_dataset(dataset)
    run = tmp_path_factory.mktemp("run")
    config = dataclasses.replace(PRESETS["tiny"](), dataset=str(dataset), out=str(run),
                                 network=learned.NetworkConfig(width=32, feedforward=64),
                                 phase1_levels=("fine", "inter"),
                                 phase1_epochs=3, phase2_epochs=3, batch_size=32,
                                 learning_rate=2e-3, precision="fp32")
    record = train(config, command="test")
    return dataset, run, config, record


def test_training_writes_weights_card_log_and_curves_and_learns(trained):
    dataset, run, config, record = trained
    for name in (WEIGHTS, MODEL_CARD, LOG_CSV, CURVES_PNG, CHECKPOINT):
        assert (run / name).is_file(), name
    assert record["validation_scenes"] == ["houses_b"] and record["test_scenes"] == ["houses_c"]
    assert "houses_c" not in record["train_scenes"]
    rows = (run / LOG_CSV).read_text().splitlines()
    assert len(rows) == 1 + config.phase1_epochs + config.phase2_epochs
    assert record["phases"]["phase1"]["val_spearman"] > 0.6
    assert record["phases"]["phase2"]["val_spearman"] > 0.6
    assert record["manifest_sha256"] in (run / MODEL_CARD).read_text()


def test_phase_two_keeps_the_epoch_best_for_both_outputs_it_ships(trained):
    """Phase 2 fine-tunes the network the accuracy output shares: the epoch kept is the best
    mean of both outputs' validation Spearman, and the record gives both of that epoch."""
    import csv

    _, run, _, record = trained
    with open(run / LOG_CSV, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["phase"] == "phase2"]
    means = [(float(r["val_spearman"]) + float(r["val_accuracy_spearman"])) / 2 for r in rows]
    kept = record["phases"]["phase2"]
    assert kept["best_epoch"] == int(np.argmax(means)) + 1
    row = rows[kept["best_epoch"] - 1]
    assert kept["val_spearman"] == pytest.approx(float(row["val_spearman"]))
    assert kept["val_accuracy_spearman"] == pytest.approx(float(row["val_accuracy_spearman"]))
    assert np.isfinite(kept["val_accuracy_spearman"])


def test_fewer_views_keeps_a_random_half_and_one_view_of_every_seen_point():
    import torch

    from recon_core.learning.train import fewer_views

    valid = torch.zeros(400, 12, dtype=torch.bool)
    counts = torch.arange(400) % 13
    for row, count in enumerate(counts):
        valid[row, :count] = True
    kept = fewer_views(valid, torch.Generator().manual_seed(0))
    assert not (kept & ~valid).any()  # only views the point had
    assert torch.equal(kept.any(dim=1), valid.any(dim=1))  # one kept wherever there was one
    share = kept.sum() / valid.sum()
    assert 0.45 < float(share) < 0.65, share  # about half, plus the one always kept


def test_the_monotone_penalty_lowers_predictions_that_rise_with_fewer_views(trained, tmp_path):
    """TrainConfig.monotone_weight: the validation share of points whose completeness rises
    when half their views go falls below the unpenalised run's."""
    import csv

    dataset, run, config, _ = trained
    penalised = tmp_path / "penalised"
    train(dataclasses.replace(config, out=str(penalised), monotone_weight=5.0), command="test")

    def last_share(directory):
        rows = list(csv.DictReader(open(directory / LOG_CSV, encoding="utf-8")))
        assert all(np.isnan(float(r["val_rises_with_fewer_views"])) for r in rows if r["phase"] == "phase1")
        return float(rows[-1]["val_rises_with_fewer_views"])

    plain, fewer = last_share(run), last_share(penalised)
    assert 0.0 <= fewer < plain, (plain, fewer)


def test_the_ranking_loss_ranks_pairs_within_a_file_and_ignores_pairs_across_files():
    import torch

    from recon_core.learning.train import rank_loss

    targets = torch.tensor([0.9, 0.1, 0.5, 0.5, 0.2])
    file_id = torch.tensor([0, 0, 1, 1, 2])  # file 1: a tie; file 2: one point alone
    ordered = torch.tensor([2.0, -2.0, 0.0, 0.0, 0.0])
    reversed_pair = torch.tensor([-2.0, 2.0, 0.0, 0.0, 0.0])
    assert float(rank_loss(ordered, targets, file_id)) == pytest.approx(np.log1p(np.exp(-4.0)))
    assert float(rank_loss(reversed_pair, targets, file_id)) == pytest.approx(np.log1p(np.exp(4.0)))
    # The tie, the lone point and every pair across files add nothing, whatever their scores.
    moved = ordered.clone()
    moved[2:] = torch.tensor([5.0, -5.0, 9.0])
    unchanged = float(rank_loss(ordered, targets, file_id))
    assert float(rank_loss(moved, targets, file_id)) == pytest.approx(unchanged)
    scores = torch.zeros(5, requires_grad=True)
    rank_loss(scores, targets, file_id).backward()
    assert scores.grad[0] < 0 < scores.grad[1]  # descent raises the better point, lowers the worse
    assert torch.equal(scores.grad[2:], torch.zeros(3))
    assert float(rank_loss(ordered, targets, torch.arange(5))) == 0.0  # no pair shares a file


def test_ranking_batches_group_each_view_band_by_file():
    """With file ids, a batch is mostly one file's points (pairs for the ranking loss), yet
    still of similar view counts, and every point is in exactly one batch."""
    import torch

    from recon_core.learning.train import _batches

    rng = np.random.default_rng(0)
    counts = torch.from_numpy(rng.integers(1, 60, 6000))
    file_id = torch.from_numpy(rng.integers(0, 30, 6000))
    points = torch.randperm(6000, generator=torch.Generator().manual_seed(0))

    def same_file_share(batches):
        pairs = [(file_id[b][:, None] == file_id[b][None, :]).float().mean() for b in batches]
        return float(np.mean(pairs))

    plain = _batches(counts, points, 64, np.random.default_rng(1))
    grouped = _batches(counts, points, 64, np.random.default_rng(1), file_id)
    assert torch.equal(torch.sort(torch.cat(grouped)).values, torch.arange(6000))
    assert same_file_share(plain) < 0.1 < 0.25 < same_file_share(grouped)
    spans = [int(counts[b].max() - counts[b].min()) for b in grouped]
    assert np.median(spans) <= 12


def test_training_with_the_ranking_loss_learns_the_order(trained, tmp_path):
    """TrainConfig.rank_weight, weighted far above the other losses: a sign or pairing error
    would teach the network the reverse order."""
    _, _, config, _ = trained
    record = train(dataclasses.replace(config, out=str(tmp_path / "ranked"), rank_weight=5.0),
                   command="test")
    assert record["phases"]["phase1"]["val_spearman"] > 0.6
    assert record["phases"]["phase2"]["val_spearman"] > 0.6
    with pytest.raises(ValueError, match="rank_weight"):
        train(dataclasses.replace(config, out=str(tmp_path / "bad"), rank_weight=float("nan")))


def test_a_finished_run_resumes_without_retraining_and_extends(trained):
    dataset, run, config, record = trained
    again = train(config, command="test")
    assert again["epochs"] == record["epochs"]
    longer = train(dataclasses.replace(config, phase2_epochs=config.phase2_epochs + 1),
                   command="test")
    assert longer["epochs"] == record["epochs"]  # phase 2 was already closed
    with pytest.raises(ValueError, match="another configuration"):
        train(dataclasses.replace(config, seed=5))


def test_a_run_on_a_dataset_regenerated_at_its_path_is_not_continued(trained, tmp_path):
    """The same configuration, the same dataset path, other labels: the checkpoint is refused
    (continuing it would ship the old network stamped with the new data's hash)."""
    import shutil

    import torch

    dataset, run, config, _ = trained
    regenerated, resumed = tmp_path / "dataset", tmp_path / "run"
    shutil.copytree(dataset, regenerated)
    shutil.copytree(run, resumed)
    manifest = json.loads((regenerated / "manifest.json").read_text())
    entry = manifest["samples"][0]
    with np.load(regenerated / entry["file"]) as data:
        arrays = dict(data)
    arrays["completeness_target"] = arrays["completeness_target"][::-1].copy()
    np.savez_compressed(regenerated / entry["file"], **arrays)
    entry["sha256"] = hashlib.sha256((regenerated / entry["file"]).read_bytes()).hexdigest()
    (regenerated / "manifest.json").write_text(json.dumps(manifest))
    # The copied run as if it had been made at this path, before the labels changed.
    state = torch.load(resumed / CHECKPOINT, weights_only=True)
    state["config"]["dataset"] = str(regenerated)
    torch.save(state, resumed / CHECKPOINT)
    moved = dataclasses.replace(config, dataset=str(regenerated), out=str(resumed))
    with pytest.raises(ValueError, match="another configuration or dataset .differing: manifest_sha256"):
        train(moved, command="test")


def test_eval_predictor_on_the_test_split_beats_chance(trained, tmp_path, capsys):
    dataset, run, _, _ = trained
    out = tmp_path / "eval.json"
    assert main(["eval", "predictor", "--dataset", str(dataset), "--weights", str(run / WEIGHTS),
                 "--precision", "fp32", "--out", str(out)]) == 0
    # Other weights than the shipped ones bring no image branch: the empty column is explained.
    assert "learned_images: not evaluated; name the image branch" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["precision"] == "fp32"
    assert {r["scene"] for r in result["rows"]} == {"houses_c"}
    assert {r["target"] for r in result["rows"]} == {"accuracy", "completeness"}
    for row in result["rows"]:
        assert row["spearman"]["learned_images"] is None and row["n_points"] > 10
        assert row["spearman"]["learned"] > 0.5
    assert result["mean"]["completeness"]["spearman"]["learned"] > 0.5
    assert out.with_suffix(".png").is_file() and (tmp_path / "eval_error_map.png").is_file()
    # The tables beside it: one line per (family, target, proxy) with that group's means.
    table = out.with_suffix(".md").read_text().splitlines()
    for target in ("accuracy", "completeness"):
        rows = [r for r in result["rows"] if r["target"] == target and r["proxy"] == "fine"]
        learned_mean = np.mean([r["spearman"]["learned"] for r in rows])
        smith_mean = np.mean([r["spearman"]["smith"] for r in rows])
        wins = sum(all(not np.isfinite(r["spearman"][b]) or r["spearman"]["learned"] > r["spearman"][b]
                       for b in ("smith", "visible_count")) for r in rows)
        assert f"| houses | {target} | fine | {len(rows)} | {learned_mean:.3f} | - | {smith_mean:.3f} |" \
            in "\n".join(table)
        assert any(line.startswith(f"| houses | {target} | fine |") and line.endswith(
            f"| {wins} of {len(rows)} |") for line in table)
    assert f"{result['mean']['completeness']['spearman']['learned']:.3f}" in table[-1]
    # Accuracy rows only where the accuracy output was trained (the run's phase-1 levels).
    phase1 = set(json.loads(learned.load_weights(run / WEIGHTS).training["config"])["phase1_levels"])
    accuracy_levels = {r["proxy"] for r in result["rows"] if r["target"] == "accuracy"}
    assert phase1 == {"fine", "inter"} and accuracy_levels == phase1  # no box accuracy rows


def test_bf16_inference_ranks_like_fp32_on_a_sample_file(trained):
    dataset, run, _, _ = trained
    entry = json.loads((dataset / "manifest.json").read_text())["samples"][-1]
    sample = read_sample_file(dataset, entry)
    outputs = {}
    for precision in ("fp32", "bf16"):
        net = learned.cast_for_precision(learned.load_weights(run / WEIGHTS).net, precision)
        outputs[precision] = learned.predict_points(net, sample.points, sample.normals,
                                                    sample.views, sample.visibility, 512, "cpu")
    assert outputs["bf16"].dtype == np.float32
    for column in range(len(learned.TARGETS)):
        assert spearman(outputs["fp32"][:, column], outputs["bf16"][:, column]) >= 0.995
    assert not np.array_equal(outputs["fp32"], outputs["bf16"])  # bf16 really ran


def test_eval_predictor_on_a_split_the_dataset_lacks_names_the_splits_it_has(trained):
    from recon_core.learning.evaluate import evaluate_predictor

    dataset, run, _, _ = trained
    lacking = r"no sample files in split 'val_2'.*its splits: .*test.*--split all"
    with pytest.raises(ValueError, match=lacking):
        evaluate_predictor(dataset, run / WEIGHTS, split="val_2")


def test_the_summary_table_groups_rows_by_family_and_counts_where_learned_beats_both():
    from recon_core.learning.evaluate import summary_table

    def row(scene, family, proxy, learned, smith, visible):
        return {"scene": scene, "family": family, "proxy": proxy, "target": "completeness",
                "spearman": {"learned": learned, "learned_images": None, "smith": smith,
                             "visible_count": visible}}

    result = {"rows": [row("industrial_0", "industrial", "box", 0.6, 0.5, 0.4),
                       row("industrial_1", "industrial", "box", 0.4, 0.5, float("nan")),
                       row("denhaag_0", "cityjson", "box", 0.3, float("nan"), 0.2)],
              "mean": {"completeness": {"n_rows": 3, "spearman": {
                  "learned": 0.433, "learned_images": None, "smith": 0.5, "visible_count": 0.3}}}}
    lines = summary_table(result).splitlines()
    assert "| industrial | completeness | box | 2 | 0.500 | - | 0.500 | 0.400 | 1 of 2 |" in lines
    # A CityJSON scene is its own group, named; a NaN heuristic (it ranks nothing) is beaten.
    assert "| denhaag_0 (CityJSON) | completeness | box | 1 | 0.300 | - | - | 0.200 | 1 of 1 |" in lines
    assert "Over all 3 completeness rows: learned 0.433, smith 0.500, visible_count 0.300." in lines


def test_train_command_and_config_errors(tmp_path):
    (tmp_path / "bad.json").write_text(json.dumps({"preset": "tiny", "epochs": 3}))
    with pytest.raises(ValueError, match="unknown training config fields"):
        load_config(str(tmp_path / "bad.json"))
    assert main(["train", "--config", "nonexistent", "--out", str(tmp_path)]) == 2
    assert main(["train", "--config", "tiny", "--dataset", str(tmp_path / "none"),
                 "--out", str(tmp_path / "run")]) == 2


def test_a_feature_table_is_the_same_whatever_the_order_of_its_entries(trained, tmp_path):
    """The cache key does not see the order of the entries, so the table must not depend on
    it: each point keeps its own file's labels (and so its level and scene). One file per
    (scene, trajectory), each at another level: the three levels of one pair share labels
    here, so files of the same pair could swap unseen."""
    from recon_core.learning.tables import build_table

    dataset = trained[0]
    pairs = {}
    for entry in json.loads((dataset / "manifest.json").read_text())["samples"]:
        pairs.setdefault((entry["scene"], entry["trajectory"]), []).append(entry)
    entries = [group[k % len(group)] for k, group in enumerate(pairs.values())][:4]
    assert len({e["scene"] for e in entries}) == 2 and len({e["level"] for e in entries}) >= 2
    first = build_table(dataset, entries, 8, tmp_path)
    cached = build_table(dataset, entries[::-1], 8, tmp_path)  # read from the cache just made
    assert [e["file"] for e in cached.files] == [e["file"] for e in first.files]
    for entry in entries:
        own = np.asarray(cached.file_id) == [e["file"] for e in cached.files].index(entry["file"])
        np.testing.assert_array_equal(np.asarray(cached.completeness)[own],
                                      read_sample_file(dataset, entry).completeness.astype(np.float32))


def test_skipping_floored_points_trains_only_points_the_predictors_answer_from_the_network():
    import torch

    from recon_core.learning.config import TrainConfig
    from recon_core.learning.tables import PointTable
    from recon_core.learning.train import _phase_points, _phases
    from recon_core.prediction.features import NUM_FEATURES

    counts = torch.tensor([0, 1, 2, 3, 5, 4])
    indptr = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(counts, 0)])
    nan = float("nan")
    table = PointTable(torch.zeros(int(counts.sum()), NUM_FEATURES, dtype=torch.float16), indptr,
                       torch.tensor([nan, 1.0, 1.0, 1.0, nan, 1.0]), torch.rand(6),
                       torch.zeros(6, dtype=torch.int64), [{"level": "fine"}])
    for skip, trained, with_accuracy in ((False, [0, 1, 2, 3, 4, 5], [1, 2, 3, 5]),
                                         (True, [3, 4, 5], [3, 5])):
        config = TrainConfig(skip_floored_points=skip)
        accuracy_phase, completeness_phase = _phases(config)
        points, accuracy_points = _phase_points(table, completeness_phase, config)
        assert points.tolist() == trained
        assert torch.nonzero(accuracy_points).ravel().tolist() == with_accuracy
        assert _phase_points(table, accuracy_phase, config)[0].tolist() == with_accuracy
