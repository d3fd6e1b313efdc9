"""The simulation lab end to end on the tiny preset: render, real photogrammetry, labels.

One residential scene, a nadir-only and an oblique flight, Fine and Box proxies; about a minute
on two cores. The labels must react to the plan the right way and the run must resume.
"""

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import touching_houses_on_terrain

from recon_core.data import DEN_HAAG
from recon_core.sim import dataset
from recon_core.sim.check import check
from recon_core.sim.scenes import GROUND, VEGETATION

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim_tiny")
    started = time.monotonic()
    manifest = dataset.generate(dataset.PRESETS["tiny"](), out)
    return out, manifest, time.monotonic() - started


def facade_recall(out, scene: str, trajectory: str, threshold: float) -> float:
    """Share of true facade samples with a reconstructed point within ``threshold``."""
    materials = np.load(out / "scenes" / scene / "materials.npy")
    samples = np.load(out / "scenes" / scene / "truth_samples.npz")
    material = materials[samples["faces"]]
    facade = (np.abs(samples["normals"][:, 2]) < 0.3) & (material != GROUND) & (material != VEGETATION)
    completeness = np.load(out / "flights" / scene / trajectory / "truth.npz")["completeness"]
    return float(np.mean(completeness[facade] <= threshold))


def test_proxy_samples_leave_out_what_the_proxy_hides():
    samples = dataset.proxy_samples(touching_houses_on_terrain(), spacing=1.0, seed=0)
    x, y, z = samples.positions.T
    under_houses = (z < 0.5) & (
        ((np.abs(x) > 0.5) & (np.abs(x) < 9.5) & (np.abs(y) < 4.5))  # the west and east houses
        | ((x > -9.5) & (x < -0.5) & (y > 7.5) & (y < 16.5)))  # the north one
    shared_wall = (np.abs(x) < 0.05) & (y > -4.5) & (y < 4.5) & (z > 0.5) & (z < 9.5)
    assert not under_houses.any() and not shared_wall.any()
    assert ((z > 9.9) & (np.abs(x) < 9.5)).sum() > 250  # the three roofs, 300 m2
    assert (z < 0.5).sum() > 2500  # the open terrain, ~3,300 m2


def test_manifest_lists_every_sample_file_with_its_checksum(tiny):
    out, manifest, _ = tiny
    config = dataset.PRESETS["tiny"]()
    expected = {f"samples/{s.name}__{level}__{t.name}.npz" for s in config.scenes
                for level in config.proxy_levels for t in config.trajectories}
    assert {entry["file"] for entry in manifest["samples"]} == expected
    for entry in manifest["samples"]:
        assert hashlib.sha256((out / entry["file"]).read_bytes()).hexdigest() == entry["sha256"]
        # Nadir flights label about a quarter (roofs and open ground), obliques about 70 %
        assert entry["split"] == "train" and entry["labelled_points"] > 0.15 * entry["points"]
    assert json.loads((out / "manifest.json").read_text())["samples"] == manifest["samples"]
    flights = len(config.trajectories) + ("inter" in config.proxy_levels)  # + the Inter pre-flight
    assert (out / "logs" / "generate.log").read_text().count("reconstructed") == flights


def test_sample_files_are_consistent(tiny):
    out, manifest, _ = tiny
    for entry in manifest["samples"]:
        with np.load(out / entry["file"]) as data:
            n, v = len(data["points"]), len(data["view_positions"])
            assert data["normals"].shape == (n, 3) and data["view_quaternions"].shape == (v, 4)
            indptr, views = data["incidence_indptr"], data["incidence_views"]
            assert len(indptr) == n + 1 and indptr[-1] == len(views) and views.max() < v
            assert np.array_equal(np.diff(indptr), data["visible_count"])
            # Shapes, and labels that rank points (their ranges hold by construction: the
            # targets are shares and inverse errors, the heuristic clipped at 0).
            assert data["smith"].shape == (n,) and np.ptp(data["smith"]) > 0
            assert 0.0 < data["completeness_target"].mean() < 1.0, entry["file"]
            finite = np.isfinite(data["accuracy_target"])
            assert finite.sum() > 10 and np.ptp(data["accuracy_target"][finite]) > 0
            assert len(data["image_paths"]) == v
            assert all((out / path).is_file() for path in data["image_paths"])


def test_nadir_only_plan_reconstructs_far_less_facade_than_oblique(tiny):
    out, _, _ = tiny
    threshold = dataset.PRESETS["tiny"]().threshold_m
    nadir = facade_recall(out, "residential_0", "nadir", threshold)
    oblique = facade_recall(out, "residential_0", "oblique", threshold)
    assert oblique > 0.05
    assert nadir < 0.3 * oblique, (nadir, oblique)
    # and the labels on the proxy carry it: facade points of the Fine proxy get more completeness
    labels = {}
    for trajectory in ("nadir", "oblique"):
        with np.load(out / f"samples/residential_0__fine__{trajectory}.npz") as data:
            walls = np.abs(data["normals"][:, 2]) < 0.3
            labels[trajectory] = data["completeness_target"][walls].mean()
    assert labels["nadir"] < 0.5 * labels["oblique"], labels


def test_labels_rank_with_the_smith_baseline_on_the_oblique_flight(tiny):
    """Not a bar for the learned model: a sanity check that labels and geometry agree."""
    from recon_core.metrics import spearman

    out, _, _ = tiny
    with np.load(out / "samples/residential_0__fine__oblique.npz") as data:
        rho = spearman(data["visible_count"].astype(float), data["completeness_target"])
    assert rho > 0.1


def test_a_second_run_resumes_and_a_lost_file_comes_back_identical(tiny):
    out, manifest, _ = tiny
    assert json.loads((out / dataset.FORMAT_FILE).read_text()) == {"format_version": dataset.FORMAT_VERSION}
    lost = out / manifest["samples"][0]["file"]
    lost.unlink()
    (out / "manifest.json").unlink()  # unfinished: format.json alone lets it resume
    flown = {path: path.stat().st_mtime_ns
             for path in (out / "flights").rglob("reconstruction.npz")}
    assert flown
    again = dataset.generate(dataset.PRESETS["tiny"](), out)
    # No flight reconstructed again: each reconstruction's marker file is untouched.
    assert {path: path.stat().st_mtime_ns for path in flown} == flown
    assert again["samples"] == manifest["samples"]  # same checksums: deterministic


def test_report_writes_plots(tiny):
    out, manifest, _ = tiny
    done = subprocess.run([sys.executable, "-m", "recon_core.cli", "sim", "report", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    pngs = {p.name for p in (out / "report").glob("*.png")}
    assert {f"{(out / e['file']).stem}.png" for e in manifest["samples"]} <= pngs
    assert {"flight_residential_0_nadir.png", "flight_residential_0_oblique.png"} <= pngs
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert len(summary["samples"]) == len(manifest["samples"])


def test_errors_shrink_without_pose_noise(tmp_path, tiny):
    """The tiny nadir flight's images reconstructed from exact poses and from three GNSS-noise
    draws of the recorded poses (one draw can be lucky; the mean is not)."""
    import trimesh

    from recon_core.geometry.views_io import load_views
    from recon_core.photogrammetry.reconstruct import inside_extent, reconstruct
    from recon_core.sim.render import POSE_NOISE_PRESETS, perturb_poses

    out, _, _ = tiny
    flight = out / "flights/residential_0/nadir"
    images = sorted((flight / "images").glob("*.png"))
    views = load_views(flight / "views.json")
    scene = trimesh.load(out / "scenes/residential_0/scene.ply", force="mesh")
    tiny_config = dataset.PRESETS["tiny"]()
    config = tiny_config.reconstruction
    extent = dataset.load_sim_scene(tiny_config.scenes[0]).extent
    surface = trimesh.proximity.ProximityQuery(scene)

    def median_errors(recorded, name):
        result = reconstruct(images, recorded, tmp_path / name, config)
        sparse = result.sparse_points[inside_extent(result.sparse_points, extent)]
        dense = result.dense_points[inside_extent(result.dense_points, extent)][::20]
        return (np.median(np.abs(surface.on_surface(sparse)[1])),
                np.median(np.abs(surface.on_surface(dense)[1])))

    exact = median_errors(views, "exact")
    noisy = np.mean([median_errors(perturb_poses(views, POSE_NOISE_PRESETS["gnss"],
                                                 np.random.default_rng(seed)), f"gnss{seed}")
                     for seed in (1, 2, 3)], axis=0)
    assert exact[0] < 0.6 * noisy[0], (exact, noisy)  # tie points
    assert exact[1] < 0.75 * noisy[1], (exact, noisy)  # dense cloud, what the labels use


def test_cityjson_scene_from_the_command_line(tmp_path):
    config = tmp_path / "config.json"
    tiny = dataset.PRESETS["tiny"]()
    config.write_text(json.dumps({"preset": "tiny", "proxy_levels": ["box"],
                                  "trajectories": [dataclasses.asdict(tiny.trajectories[0])]}))
    done = subprocess.run([sys.executable, "-m", "recon_core.cli", "sim", "generate", "--config",
                           str(config), "--scene-file", str(DEN_HAAG), "--crop-size", "60",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    (entry,) = manifest["samples"]
    assert entry["family"] == "cityjson" and entry["level"] == "box"
    assert entry["labelled_points"] > 0
    # The predictors are evaluated on it like on any dataset of the lab (its scene is 'train').
    done = subprocess.run([sys.executable, "-m", "recon_core.cli", "eval", "predictor", "--dataset",
                           str(tmp_path / "out"), "--split", "all", "--out", str(tmp_path / "eval.json")],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = json.loads((tmp_path / "eval.json").read_text())["rows"]
    assert {(r["scene"], r["proxy"], r["target"]) for r in rows} == {(entry["scene"], "box", "completeness")}
    with np.load(tmp_path / "out" / entry["file"]) as sample:
        labelled = int(np.isfinite(sample["completeness_target"]).sum())
    assert all(r["n_points"] == labelled > 0 and np.isfinite(r["spearman"]["smith"]) for r in rows)


def micro_config() -> dataset.SimConfig:
    """One 60 m scene (the smallest a scene may be), a nadir flight of a few images, the Box
    proxy only (no pre-flight): seconds."""
    return dataset.SimConfig(
        scenes=[dataset.SceneSpec("residential_9", "residential", seed=9, size_m=60.0)],
        trajectories=[dataset.TrajectorySpec("nadir", "nadir", altitude=50.0, front_overlap=0.6,
                                             side_overlap=0.5)],
        proxy_levels=("box",), image_width=320, image_height=240, sample_spacing=2.0,
        truth_spacing=0.5, test_families=())


@pytest.mark.parametrize("mode", ["workers", "ray"])
def test_flight_jobs_in_other_processes_match_the_in_process_run(mode, tmp_path):
    """A real flight job (render, reconstruct, evaluate, label) through local workers and
    through Ray writes the files the in-process run writes, with the same labels."""
    config = micro_config()
    outputs = {}
    for name, workers, address in (("inline", 1, None),
                                   (mode, 2 if mode == "workers" else 1, "local" if mode == "ray" else None)):
        out = tmp_path / name
        dataset.build_scene(out, config.scenes[0], config)
        jobs = [(dataset.label_flight, (out, config.scenes[0], config.trajectories[0], config)),
                (os.getpid, ())]
        results = list(dataset._run(jobs, workers, address, name))  # in order of completion
        entries = next(r for r in results if isinstance(r, list))
        pid = next(r for r in results if isinstance(r, int))
        if name != "inline":
            assert pid != os.getpid()
        outputs[name] = out, entries
    if mode == "ray":
        import ray

        ray.shutdown()
    (inline, inline_entries), (other, other_entries) = outputs["inline"], outputs[mode]
    assert [e["file"] for e in inline_entries] == [e["file"] for e in other_entries]
    files = sorted(p.relative_to(inline) for p in inline.rglob("*") if p.is_file() and "recon" not in p.parts)
    assert files == sorted(p.relative_to(other) for p in other.rglob("*")
                           if p.is_file() and "recon" not in p.parts)
    for entry in inline_entries:
        with np.load(inline / entry["file"]) as a, np.load(other / entry["file"]) as b:
            assert np.array_equal(a["points"], b["points"])
            # COLMAP's multi-threaded stages may differ in the last digits between processes
            assert np.nanmax(np.abs(a["completeness_target"] - b["completeness_target"])) <= 0.05
            assert np.mean(np.isfinite(a["accuracy_target"]) == np.isfinite(b["accuracy_target"])) > 0.95


def test_two_scenes_flown_the_same_way_get_different_pose_errors():
    config = dataset.PRESETS["tiny"]()
    views = micro_views()
    errors = [dataset.recorded_poses(views, scene, "nadir", config).positions - views.positions
              for scene in ("residential_0", "residential_1")]
    again = dataset.recorded_poses(views, "residential_0", "nadir", config).positions - views.positions
    assert np.array_equal(errors[0], again)  # reproducible
    assert np.corrcoef(errors[0].ravel(), errors[1].ravel())[0, 1] < 0.5


def micro_views():
    from recon_core.geometry.camera import CameraModel, ViewSet
    from recon_core.geometry.frames import gimbal_to_optical

    positions = np.array([[x, y, 40.0] for x in range(-20, 21, 10) for y in range(-20, 21, 10)], float)
    rotations = np.stack([gimbal_to_optical(0.0, -90.0)] * len(positions))
    return ViewSet(positions, rotations, CameraModel.from_hfov(320, 240, 70.0))


def test_check_passes_a_sound_dataset_and_catches_a_corrupt_one(tiny, tmp_path):
    out, manifest, _ = tiny
    command = [sys.executable, "-m", "recon_core.cli", "sim", "check"]
    done = subprocess.run(command + [str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "train/fine/oblique" in done.stdout
    report = json.loads((out / "check.json").read_text())
    assert report["ok"] and len(report["files"]) == len(manifest["samples"])
    images = sum(len(list(p.glob("*.png"))) for p in (out / "flights").glob("*/*/images"))
    assert report["stage_seconds"]["images"] == images and report["stage_seconds"]["render"] > 0
    completeness = np.load(out / "flights" / "residential_0" / "oblique" / "truth.npz")["completeness"]
    threshold = manifest["threshold_m"]
    recall = report["flights"]["residential_0/oblique"]["recall"]
    assert np.isclose(recall, np.mean(completeness <= threshold))

    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "manifest.json").write_text((out / "manifest.json").read_text())
    (copy / "samples").mkdir()
    first, second = manifest["samples"][0]["file"], manifest["samples"][1]["file"]
    corrupt = bytearray((out / first).read_bytes())
    corrupt[len(corrupt) // 2] ^= 0xFF
    (copy / first).write_bytes(bytes(corrupt))
    with np.load(out / second) as data:  # re-saved with a label out of range
        arrays = {key: data[key] for key in data.files}
    arrays["completeness_target"][0] = 1.5
    np.savez(copy / second, **arrays)
    entries = {e["file"]: e for e in manifest["samples"]}
    entries[second]["sha256"] = hashlib.sha256((copy / second).read_bytes()).hexdigest()
    (copy / "manifest.json").write_text(json.dumps({**manifest, "samples": list(entries.values())}))
    done = subprocess.run(command + [str(copy)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 1
    assert f"{first}: checksum differs" in done.stderr
    assert f"{second}: completeness_target outside [0, 1]" in done.stderr
    assert f"{manifest['samples'][2]['file']}: missing" in done.stderr


def test_check_catches_labels_that_ignore_coverage(tiny, tmp_path):
    """The same files with each completeness label shuffled among its points: sound arrays,
    checksums that match, and labels that no longer rise with the views."""
    out, manifest, _ = tiny
    copy = tmp_path / "shuffled"
    (copy / "samples").mkdir(parents=True)
    rng = np.random.default_rng(0)
    entries = []
    for entry in manifest["samples"]:
        with np.load(out / entry["file"]) as data:
            arrays = {key: data[key] for key in data.files}
        arrays["completeness_target"] = rng.permutation(arrays["completeness_target"])
        np.savez(copy / entry["file"], **arrays)
        entries.append({**entry, "sha256": hashlib.sha256((copy / entry["file"]).read_bytes()).hexdigest()})
    (copy / "manifest.json").write_text(json.dumps({**manifest, "samples": entries}))
    done = subprocess.run([sys.executable, "-m", "recon_core.cli", "sim", "check", str(copy)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 1
    assert "completeness rises with the number of views in only 0%" in done.stderr, done.stderr


def test_coverage_gain_compares_untriangulable_points_with_the_rest():
    from recon_core.sim.check import coverage_gain

    counts = np.repeat([0, 1, 3, 4, 6], 40)
    complete = (counts >= 3).astype(float)
    assert coverage_gain(counts, complete) == 1.0
    assert abs(coverage_gain(counts, np.random.default_rng(0).permutation(complete))) < 0.3
    assert np.isnan(coverage_gain(np.full(100, 5), np.ones(100)))  # nothing unseen to compare


def test_a_flight_aligned_by_an_older_version_is_labelled_again(tmp_path):
    from recon_core.sim.labels import ALIGNMENT_VERSION

    config = micro_config()
    scene, flight = config.scenes[0], config.trajectories[0]
    dataset.build_scene(tmp_path, scene, config)
    [entry] = dataset.label_flight(tmp_path, scene, flight, config)
    folder = tmp_path / "flights" / scene.name / flight.name
    stale = json.loads((folder / "alignment.json").read_text())
    assert stale["version"] == ALIGNMENT_VERSION
    (folder / "alignment.json").write_text(json.dumps({**stale, "version": ALIGNMENT_VERSION - 1}))
    samples = tmp_path / entry["file"]
    samples.write_bytes(b"labels of the old alignment")
    [again] = dataset.label_flight(tmp_path, scene, flight, config)
    assert json.loads((folder / "alignment.json").read_text())["version"] == ALIGNMENT_VERSION
    with np.load(samples) as data:  # rewritten, no longer the stale file
        assert len(data["points"]) == entry["points"]
    assert again["sha256"] == entry["sha256"]


def test_a_dataset_of_another_format_is_not_finished_with_this_chain(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": dataset.FORMAT_VERSION - 1}))
    with pytest.raises(ValueError, match=f"format {dataset.FORMAT_VERSION - 1} dataset"):
        dataset.generate(dataset.PRESETS["tiny"](), tmp_path)
    assert not (tmp_path / "scenes").exists()  # refused before anything was made


def test_check_refuses_a_dataset_of_another_format(tiny, tmp_path):
    out, manifest, _ = tiny
    assert not [p for p in check(out).problems if "format" in p]
    old = tmp_path / "old"
    old.mkdir()
    (old / "manifest.json").write_text(json.dumps({**manifest, "format_version": dataset.FORMAT_VERSION - 1}))
    assert any(f"format {dataset.FORMAT_VERSION - 1}" in p for p in check(old).problems)


def test_an_unfinished_dataset_of_another_format_is_not_finished_either(tmp_path):
    started = tmp_path / "started_by_this_format"
    started.mkdir()
    (started / dataset.FORMAT_FILE).write_text(json.dumps({"format_version": dataset.FORMAT_VERSION}))
    dataset._check_format(started)  # resumable
    (started / dataset.FORMAT_FILE).write_text(json.dumps({"format_version": dataset.FORMAT_VERSION - 1}))
    with pytest.raises(ValueError, match=f"format {dataset.FORMAT_VERSION - 1} dataset"):
        dataset._check_format(started)
    older = tmp_path / "started_before_format_files"
    older.mkdir()
    (older / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="format < 4 dataset"):
        dataset.generate(dataset.PRESETS["tiny"](), older)
    assert not (older / "scenes").exists()


def test_the_image_branch_trains_on_the_dataset_and_fills_the_eval_column(tiny, tmp_path):
    from recon_core.learning.config import PRESETS as TRAIN_PRESETS
    from recon_core.learning.evaluate import evaluate_predictor
    from recon_core.learning.train_images import (
        CHECKPOINT,
        CURVES_PNG,
        LOG_CSV,
        MODEL_CARD,
        WEIGHTS,
        train_images,
    )

    out, _, _ = tiny
    run = tmp_path / "run"
    config = dataclasses.replace(TRAIN_PRESETS["images_tiny"](), dataset=str(out), out=str(run))
    record = train_images(config, command="test")
    assert (run / WEIGHTS).is_file() and record["manifest_sha256"] in (run / MODEL_CARD).read_text()
    for name in (CHECKPOINT, LOG_CSV, CURVES_PNG):
        assert (run / name).is_file(), name
    assert len((run / LOG_CSV).read_text().splitlines()) == 1 + config.epochs
    # One more epoch in the same folder continues from the checkpoint instead of starting over.
    longer = train_images(dataclasses.replace(config, epochs=config.epochs + 1), command="test")
    earlier, now = json.loads(record["history"]), json.loads(longer["history"])
    assert len(now) == config.epochs + 1 and now[:config.epochs] == earlier
    with pytest.raises(ValueError, match="another configuration"):
        train_images(dataclasses.replace(config, learning_rate=2 * config.learning_rate), command="test")
    # The feature network in the folder was pretrained with other settings: not silently reused.
    with pytest.raises(ValueError, match="pretrained on other pre-flight images or settings"):
        train_images(dataclasses.replace(config, pretrain_steps=config.pretrain_steps + 1), command="test")
    assert record["feature_network"]["steps"] == config.pretrain_steps
    assert record["train_points"] > 0 and np.isfinite(record["val_spearman_learned_images"])
    result = evaluate_predictor(out, split="all", image_weights=run / WEIGHTS)
    completeness = [r["spearman"] for r in result["rows"] if r["target"] == "completeness"]
    accuracy = [r["spearman"] for r in result["rows"] if r["target"] == "accuracy"]
    assert completeness and all(np.isfinite(r["learned_images"]) for r in completeness)
    assert all(r["learned_images"] is None for r in accuracy)
    assert any(abs(r["learned_images"] - r["learned"]) > 1e-4 for r in completeness)  # it trained
    assert result["mean"]["completeness"]["learned_images_rows"] == len(completeness)

    # The monotone penalty, on the same tables and feature network: the validation points'
    # predictions rise less when half their views go. (The share rising by over 0.05 can be
    # the frozen spatial network's alone: with the weights shipped on 2026-12-22 it was the
    # same with and without the penalty.)
    penalised = train_images(dataclasses.replace(
        config, out=str(tmp_path / "penalised"), monotone_weight=20.0,
        feature_weights=str(run / "image_features.pt"), cache_dir=str(run / "cache")), command="test")

    def last_rise(record):
        return json.loads(record["history"])[-1]["val_mean_rise_with_fewer_views"]

    assert 0.0 <= last_rise(penalised) < last_rise(record), (last_rise(record), last_rise(penalised))


def test_depth_maps_round_trip_with_far_and_missing_hits_as_no_hit(tmp_path):
    """A depth beyond float16's range (a ray grazing a ground plane to the horizon) is stored
    as no hit, like a ray that meets nothing, without an overflow warning; near depths come
    back to float16's precision."""
    import warnings

    from recon_core.sim.dataset import load_depth, save_depth

    depth = np.array([[12.25, 99.9], [np.inf, 1.0e6]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        save_depth(tmp_path / "d.npz", depth)
    loaded = load_depth(tmp_path / "d.npz")
    np.testing.assert_allclose(loaded[0], depth[0], rtol=1e-3)
    assert np.isposinf(loaded[1]).all()
