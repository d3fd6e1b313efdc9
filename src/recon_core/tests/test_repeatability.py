"""recon sim repeat: the agreement of two draws of a flight's labels, on synthetic flights."""

import dataclasses
import json

import numpy as np
import pytest

from recon_core.sim.dataset import PRESETS
from recon_core.sim.labels import accuracy_target, completeness_target
from recon_core.sim.repeatability import agreement_report, format_agreement, repeat_config

SCENE, FLIGHT, THRESHOLD = "residential_0", "nadir", 0.3


def _flight_truth(reconstructed_left: bool):
    """A 100 m strip: true samples every 0.25 m, reconstructed points every 0.05 m. One half
    of the strip is reconstructed (within the threshold) and accurate, the other is not."""
    truth = np.stack([np.arange(0.0, 100.0, 0.25), np.zeros(400), np.zeros(400)], axis=1)
    left = truth[:, 0] < 50.0
    completeness = np.where(left == reconstructed_left, 0.05, 2.0)
    points = np.stack([np.arange(0.0, 100.0, 0.05), np.zeros(2000), np.zeros(2000)], axis=1)
    # error grows away from the good half, so the accuracy labels rank the points along it
    distance = points[:, 0] if reconstructed_left else 100.0 - points[:, 0]
    return truth, completeness, points, 0.01 + 0.002 * distance


@pytest.fixture
def dataset(tmp_path):
    """A dataset folder holding one sample file, labelled from a flight good on the left."""
    config = dataclasses.replace(PRESETS["tiny"](), completeness_threshold=THRESHOLD)
    (tmp_path / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    truth, completeness, points, accuracy = _flight_truth(reconstructed_left=True)
    (tmp_path / "scenes" / SCENE).mkdir(parents=True)
    np.savez(tmp_path / "scenes" / SCENE / "truth_samples.npz", positions=truth)
    proxy_points = np.stack([np.arange(0.5, 100.0, 1.0), np.zeros(100), np.zeros(100)], axis=1)
    (tmp_path / "samples").mkdir()
    np.savez(tmp_path / "samples" / f"{SCENE}__fine__{FLIGHT}.npz", points=proxy_points,
             threshold_m=np.float64(THRESHOLD),
             smith=np.linspace(1.0, 0.0, 100),  # a heuristic that ranks the left half first
             completeness_target=completeness_target(proxy_points, truth, completeness,
                                                     threshold=THRESHOLD),
             accuracy_target=accuracy_target(proxy_points, points, accuracy))
    return tmp_path


def _repeat(tmp_path, reconstructed_left: bool):
    repeat = tmp_path / "repeat"
    (repeat / "flights" / SCENE / FLIGHT).mkdir(parents=True)
    _, completeness, points, accuracy = _flight_truth(reconstructed_left)
    np.savez(repeat / "flights" / SCENE / FLIGHT / "truth.npz", points=points.astype(np.float32),
             accuracy=accuracy.astype(np.float32), completeness=completeness.astype(np.float32))
    return repeat


def test_a_repeat_that_reconstructs_the_same_half_agrees(dataset, tmp_path):
    report = agreement_report(dataset, _repeat(tmp_path, reconstructed_left=True), SCENE, [FLIGHT])
    (row,) = report["rows"]
    assert row["completeness"]["repeat_spearman"] > 0.99
    assert row["accuracy"]["repeat_spearman"] > 0.99 and row["accuracy"]["n_points"] == 100
    assert row["completeness"]["smith_spearman"] > 0.8  # the heuristic is scored on the dataset's labels
    assert json.loads((tmp_path / "repeat" / "repeat.json").read_text()) == report
    assert "| nadir | fine | 1.000 | 1.000 |" in format_agreement(report)


def test_a_repeat_that_reconstructs_the_other_half_disagrees(dataset, tmp_path):
    """Labelled from the repeat's own flight, not the dataset's: the order reverses."""
    (row,) = agreement_report(dataset, _repeat(tmp_path, reconstructed_left=False), SCENE,
                              [FLIGHT])["rows"]
    assert row["completeness"]["repeat_spearman"] < -0.8
    assert row["accuracy"]["repeat_spearman"] < -0.8
    assert row["completeness"]["mean"] == pytest.approx(row["completeness"]["repeat_mean"], abs=0.02)


def test_a_repeat_needs_another_seed_and_names_the_dataset_has(dataset):
    config = repeat_config(dataset, SCENE, [FLIGHT], seed=5)
    assert config.seed == 5 and [s.name for s in config.scenes] == [SCENE]
    assert config.threshold_m == THRESHOLD  # pinned: the repeat's labels use the dataset's
    with pytest.raises(ValueError, match="the dataset's own seed"):
        repeat_config(dataset, SCENE, [FLIGHT], seed=0)
    with pytest.raises(ValueError, match="no scene 'downtown_9'"):
        repeat_config(dataset, "downtown_9", [FLIGHT], seed=1)
    with pytest.raises(ValueError, match=r"no trajectories \['spiral'\]"):
        repeat_config(dataset, SCENE, ["spiral"], seed=1)
