"""`recon sim repeat`: how far a dataset's labels reproduce when the same views are flown again.

A label is one flight's outcome: GNSS noise, image noise, the facade textures and the
photogrammetry's random sampling all move it. Flying a scene's trajectories again with
another seed, reconstructing them with the same chain and labelling the dataset's own sample
points from them gives the labels a second draw. The Spearman correlation between the two
draws bounds what any predictor can reach against one of them: if a label is a reproducible
part plus independent noise of equal size in both draws, the best predictor's Spearman with a
draw is about the square root of the draws' Spearman (README, simulation lab).

The repeat keeps the dataset's scene folder (true mesh, true-surface samples, proxies) and its
pre-flight, hard-linked where the file system allows, so both draws are labelled on the same
points against the same truth.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import numpy as np

from recon_core.atomic_files import write_json_atomically
from recon_core.metrics import spearman
from recon_core.sim.dataset import config_from_json, generate
from recon_core.sim.labels import accuracy_target, completeness_target


def _link_or_copy(source: str, destination: str) -> None:
    """A hard link (a copy across file systems); a file already there is kept."""
    if not os.path.exists(destination):
        try:
            os.link(source, destination)
        except OSError:
            shutil.copy2(source, destination)


def _link_tree(source: Path, target: Path) -> None:
    shutil.copytree(source, target, copy_function=_link_or_copy, dirs_exist_ok=True)


def repeat_config(dataset: Path, scene: str, trajectories: list[str], seed: int):
    """The dataset's own SimConfig, reduced to one scene and some of its trajectories, with
    another seed and the dataset's completeness threshold pinned."""
    config = config_from_json(Path(dataset) / "config.json")
    if seed == config.seed:
        raise ValueError(f"--seed {seed} is the dataset's own seed: a repeat needs another")
    scenes = [s for s in config.scenes if s.name == scene]
    if not scenes:
        raise ValueError(f"{dataset} has no scene {scene!r} (its scenes: "
                         f"{', '.join(s.name for s in config.scenes)})")
    known = {t.name: t for t in config.trajectories}
    unknown = sorted(set(trajectories) - set(known))
    if unknown:
        raise ValueError(f"{dataset} has no trajectories {unknown} (its trajectories: "
                         f"{', '.join(known)})")
    return dataclasses.replace(config, seed=seed, scenes=scenes,
                               trajectories=[known[name] for name in trajectories],
                               completeness_threshold=config.threshold_m)


def repeat_flights(dataset: Path, scene: str, trajectories: list[str], seed: int, out: Path,
                   workers: int = 1) -> None:
    """Fly ``trajectories`` of ``scene`` again into ``out`` (resumable, as `recon sim generate`)."""
    dataset, out = Path(dataset), Path(out)
    config = repeat_config(dataset, scene, trajectories, seed)
    scene_dir = dataset / "scenes" / scene
    if not (scene_dir / "truth_samples.npz").is_file():
        raise ValueError(f"{scene_dir} is not built yet: generate the dataset first")
    _link_tree(scene_dir, out / "scenes" / scene)
    preflight = dataset / "flights" / scene / config.preflight.name
    if preflight.is_dir():
        _link_tree(preflight, out / "flights" / scene / config.preflight.name)
    generate(config, out, workers=workers)


def label_agreement(dataset: Path, repeat: Path, scene: str, trajectory: str, level: str) -> dict:
    """The dataset's labels of one sample file against the repeat flight's labels of the same
    points, with Smith's heuristic against the dataset's labels beside them."""
    dataset, repeat = Path(dataset), Path(repeat)
    truth_positions = np.load(dataset / "scenes" / scene / "truth_samples.npz")["positions"]
    with np.load(dataset / "samples" / f"{scene}__{level}__{trajectory}.npz") as sample, \
            np.load(repeat / "flights" / scene / trajectory / "truth.npz") as again:
        points, threshold, smith = sample["points"], float(sample["threshold_m"]), sample["smith"]
        completeness, accuracy = sample["completeness_target"], sample["accuracy_target"]
        repeat_completeness = completeness_target(points, truth_positions, again["completeness"],
                                                  threshold=threshold)
        repeat_accuracy = accuracy_target(points, again["points"].astype(float), again["accuracy"])
    labelled = np.isfinite(accuracy)
    both = labelled & np.isfinite(repeat_accuracy)
    return {"scene": scene, "trajectory": trajectory, "proxy": level, "n_points": int(len(points)),
            "completeness": {"repeat_spearman": spearman(completeness, repeat_completeness),
                             "smith_spearman": spearman(smith, completeness),
                             "mean": float(completeness.mean()),
                             "repeat_mean": float(repeat_completeness.mean())},
            "accuracy": {"n_points": int(both.sum()),
                         "repeat_spearman": spearman(accuracy[both], repeat_accuracy[both])
                         if both.sum() >= 3 else None,
                         "smith_spearman": spearman(smith[labelled], accuracy[labelled])
                         if labelled.sum() >= 3 else None}}


def agreement_report(dataset: Path, repeat: Path, scene: str, trajectories: list[str]) -> dict:
    """label_agreement for every proxy level of each repeated trajectory; written to
    ``repeat/repeat.json``."""
    levels = config_from_json(Path(dataset) / "config.json").proxy_levels
    rows = [label_agreement(dataset, repeat, scene, trajectory, level)
            for trajectory in trajectories for level in levels
            if (Path(dataset) / "samples" / f"{scene}__{level}__{trajectory}.npz").is_file()]
    report = {"dataset": str(dataset), "repeat": str(repeat), "rows": rows}
    write_json_atomically(Path(repeat) / "repeat.json", report)
    return report


def format_agreement(report: dict) -> str:
    """A Markdown table of agreement_report."""
    def number(value):
        return "-" if value is None else f"{value:.3f}"

    lines = ["| trajectory | proxy | completeness: repeat | ceiling | Smith | accuracy: repeat | "
             "ceiling | Smith |", "|---|---|---|---|---|---|---|---|"]
    for row in report["rows"]:
        cells = [row["trajectory"], row["proxy"]]
        for target in ("completeness", "accuracy"):
            repeat = row[target]["repeat_spearman"]
            ceiling = None if repeat is None else float(np.sqrt(max(repeat, 0.0)))
            cells += [number(repeat), number(ceiling), number(row[target]["smith_spearman"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
