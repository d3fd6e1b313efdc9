"""`recon eval predictor`: Spearman of each predictor with the true targets, per sample file.

Rows are (scene, proxy level, trajectory, target): accuracy on the levels the network's
accuracy output was trained for (phase 1: Fine and Inter, as the paper's Table 1), where labels
exist, and completeness on every level. ``learned`` is served through the same code as the prediction service
(learned.predict_points on the file's incidence); ``learned_images`` (completeness rows only)
is the image branch (image_branch.predict_with_images: the spatial network plus the scene's
pre-flight images, seen on the file's proxy), null where no image weights are given or the
file has no pre-flight images.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from recon_core.learning.tables import read_manifest, read_sample_file
from recon_core.metrics import spearman
from recon_core.prediction.image_branch import (
    feature_maps,
    load_image_weights,
    predict_with_images,
    read_rgb,
)
from recon_core.prediction.learned import (
    TARGETS,
    cast_for_precision,
    floor_few_views,
    load_weights,
    predict_points,
    resolve_device,
    resolve_precision,
)
from recon_core.prediction.models import SHIPPED_IMAGE_WEIGHTS, SHIPPED_WEIGHTS

BASELINES = ("smith", "visible_count")
ACCURACY_LEVELS = ("fine", "inter")
"""Proxy levels of the accuracy rows when the weights do not record their phase-1 levels."""


def evaluate_predictor(dataset: Path, weights: Path | None = None, split: str = "test",
                       device: str = "auto", batch_size: int = 2048,
                       plot: Path | None = None, error_map: Path | None = None,
                       image_weights: Path | None = None, precision: str = "auto") -> dict:
    """{"rows": [...], "mean": {target: {...}}} (schema in the module docstring). ``plot``: the
    hexbins of predicted against true; ``error_map``: the completeness of one file (its first
    Fine proxy, else its first file) on the proxy, true, learned and Smith, seen from above.
    ``image_weights``: a learned_images file (default: the shipped one, when it ships and
    ``weights`` is the shipped spatial network too, so both columns share one). ``precision``:
    the spatial network's, as recon_predictor serves it (auto: bf16 where the CPU has native
    bf16, else fp32); the image branch runs in fp32, as served."""
    device = resolve_device(device)
    model = load_weights(Path(weights or SHIPPED_WEIGHTS), device)
    if image_weights is None and weights is None and SHIPPED_IMAGE_WEIGHTS.is_file():
        image_weights = SHIPPED_IMAGE_WEIGHTS  # the shipped pair; other weights name their own
    images = None
    if image_weights:
        image_model = load_image_weights(image_weights, device)
        if not _same_network(image_model.spatial.net, model.net):
            raise ValueError(f"{image_weights} was trained on another spatial network than "
                             f"{weights or SHIPPED_WEIGHTS}: learned and learned_images would not "
                             "share one, and their difference would mean nothing")
        images = ImageColumn(Path(dataset), image_model, batch_size, device)
    precision = resolve_precision(precision, device)
    net = cast_for_precision(model.net, precision)
    manifest = read_manifest(Path(dataset))
    entries = [e for e in manifest["samples"] if split == "all" or e["split"] == split]
    if not entries:
        splits = sorted({e["split"] for e in manifest["samples"]})
        raise ValueError(f"{dataset} has no sample files in split {split!r} (its splits: "
                         f"{', '.join(splits) or 'none'}); --split all evaluates every file, e.g. "
                         "of a dataset made from a CityJSON file alone, whose scenes are all 'train'")
    accuracy_levels = set(json.loads(model.training.get("config", "{}")).get(
        "phase1_levels", ACCURACY_LEVELS))
    rows, pairs = [], {target: ([], []) for target in TARGETS}
    mapped = next((e for e in entries if e["level"] == "fine"), entries[0])
    for entry in tqdm(entries, desc="sample files", leave=False):
        sample = read_sample_file(Path(dataset), entry)
        outputs = predict_points(net, sample.points, sample.normals, sample.views,
                                 sample.visibility, batch_size, device)
        for column, target in enumerate(TARGETS):
            truth = sample.accuracy if target == "accuracy" else sample.completeness
            labelled = np.isfinite(truth)
            if labelled.sum() < 3 or target == "accuracy" and entry["level"] not in accuracy_levels:
                continue
            predicted = floor_few_views(model.scales[target].decode(outputs[:, column]),
                                        sample.visibility.counts(), net.config.min_views)
            pairs[target][0].append(predicted[labelled])
            pairs[target][1].append(truth[labelled])
            with_images = images.completeness(entry, sample) \
                if images is not None and target == "completeness" else None
            rows.append({"scene": entry["scene"], "family": entry.get("family", entry["scene"]),
                         "proxy": entry["level"],
                         "trajectory": entry["trajectory"], "target": target,
                         "n_points": int(labelled.sum()),
                         "spearman": {"learned": spearman(predicted, truth),
                                      "learned_images": None if with_images is None
                                      else spearman(with_images, truth),
                                      "smith": spearman(sample.smith, truth),
                                      "visible_count": spearman(sample.visible_count, truth)}})
            if error_map is not None and entry is mapped and target == "completeness":
                _error_map(error_map, entry, sample, predicted, truth)
    if plot is not None:
        _hexbins(plot, pairs)
    return {"dataset": str(dataset), "split": split, "weights": str(weights or SHIPPED_WEIGHTS),
            "image_weights": str(image_weights) if image_weights else None,
            "precision": precision, "rows": rows, "mean": _means(rows)}


def _same_network(first, second) -> bool:
    """Whether two spatial networks hold the same weights and settings (min_views among them)."""
    a, b = first.state_dict(), second.state_dict()
    return first.config == second.config and a.keys() == b.keys() \
        and all(torch.equal(a[k].cpu(), b[k].cpu()) for k in a)


class ImageColumn:
    """learned_images on sample files: pre-flight feature maps once per scene, the proxy's ray
    caster once per (scene, level)."""

    def __init__(self, dataset: Path, model, batch_size: int, device: str):
        self.dataset, self.model, self.batch_size, self.device = dataset, model, batch_size, device
        self._maps: dict[str, object] = {}
        self._casters: dict[tuple[str, str], object] = {}

    def completeness(self, entry: dict, sample) -> np.ndarray | None:
        import trimesh

        from recon_core.geometry.visibility import RayCaster

        if sample.preflight is None:
            return None
        scene, level = entry["scene"], entry["level"]
        if scene not in self._maps:
            self._maps = {scene: feature_maps(self.model.features, [
                read_rgb(self.dataset / p) for p in sample.preflight_image_paths])}
        if (scene, level) not in self._casters:
            mesh = trimesh.load(self.dataset / "scenes" / scene / f"proxy_{level}.ply", force="mesh")
            self._casters = {(scene, level): RayCaster(mesh)}
        return predict_with_images(self.model, sample.points, sample.normals, sample.views,
                                   sample.visibility, sample.preflight, self._maps[scene],
                                   self._casters[(scene, level)], self.batch_size, self.device)


def _means(rows: list[dict]) -> dict:
    """Per target: mean Spearman of each predictor, and the mean absolute and relative increase
    of learned over each baseline, and of learned_images over learned and each baseline on the
    rows that have it. Relative = mean increase / mean |baseline| over the same rows: a ratio
    per row would let one baseline near 0 (accuracy's) swamp the mean, or flip its sign."""
    means = {}
    for target in TARGETS:
        chosen = [r["spearman"] for r in rows if r["target"] == target]
        if not chosen:
            continue
        learned = np.array([r["learned"] for r in chosen], dtype=float)
        entry = {"n_rows": len(chosen), "spearman": {"learned": float(np.nanmean(learned)),
                                                     "learned_images": None}}
        for baseline in BASELINES:
            values = np.array([r[baseline] for r in chosen], dtype=float)
            entry["spearman"][baseline] = float(np.nanmean(values))
            entry[f"increase_over_{baseline}"] = _increase(learned, values)
        with_images = [r for r in chosen if r["learned_images"] is not None]
        if with_images:  # over the rows that have it
            images = np.array([r["learned_images"] for r in with_images], dtype=float)
            entry["spearman"]["learned_images"] = float(np.nanmean(images))
            entry["learned_images_rows"] = len(with_images)
            entry["learned_images_increase"] = {
                name: _increase(images, np.array([r[name] for r in with_images], dtype=float))
                for name in ("learned", *BASELINES)}
        means[target] = entry
    return means


def _increase(values: np.ndarray, baseline: np.ndarray) -> dict:
    """Mean absolute increase of ``values`` over ``baseline`` (rows where both are finite),
    and that divided by the baseline's mean magnitude over those rows."""
    both = np.isfinite(values) & np.isfinite(baseline)
    if not both.any():
        return {"absolute": None, "relative": None}
    absolute = float(np.mean(values[both] - baseline[both]))
    scale = float(np.mean(np.abs(baseline[both])))
    return {"absolute": absolute, "relative": absolute / scale if scale > 0 else None}


PREDICTOR_COLUMNS = ("learned", "learned_images") + BASELINES


def _scene_group(row: dict) -> str:
    """A row's group in the tables: its procedural family, or for a scene made from a
    CityJSON file (family "cityjson") the scene itself, since such scenes share no family."""
    family = row.get("family", row["scene"])
    return f"{row['scene']} (CityJSON)" if family == "cityjson" else family


def summary_table(result: dict) -> str:
    """The evaluation as the README's tables: per (scene family, target, proxy level) the
    number of rows, each predictor's mean Spearman over them ('-': none finite), and on how
    many of them ``learned`` beats both heuristics (a heuristic whose Spearman is NaN, a
    constant prediction that ranks nothing, counts as beaten); then each target's mean over
    all rows."""
    proxies = ("fine", "inter", "coarse", "box")
    groups: dict[tuple, list[dict]] = {}
    for row in sorted(result["rows"], key=lambda r: (TARGETS.index(r["target"]),
                                                     proxies.index(r["proxy"]))):
        groups.setdefault((_scene_group(row), row["target"], row["proxy"]), []).append(
            row["spearman"])

    def mean(values) -> str:
        values = [v for v in values if v is not None and np.isfinite(v)]
        return f"{np.mean(values):.3f}" if values else "-"

    lines = ["| scenes | target | proxy | rows | " + " | ".join(PREDICTOR_COLUMNS)
             + " | rows learned wins |", "|---" * (5 + len(PREDICTOR_COLUMNS)) + "|"]
    for family in dict.fromkeys(_scene_group(r) for r in result["rows"]):
        for (group_family, target, proxy), rhos in groups.items():
            if group_family != family:
                continue
            wins = sum(np.isfinite(r["learned"]) and all(
                not np.isfinite(r[b]) or r["learned"] > r[b] for b in BASELINES) for r in rhos)
            lines.append(f"| {family} | {target} | {proxy} | {len(rhos)} | "
                         + " | ".join(mean(r[name] for r in rhos) for name in PREDICTOR_COLUMNS)
                         + f" | {wins} of {len(rhos)} |")
    lines.append("")
    for target, entry in result["mean"].items():
        rho = entry["spearman"]
        lines.append(f"Over all {entry['n_rows']} {target} rows: " + ", ".join(
            f"{name} {mean([rho[name]])}" for name in PREDICTOR_COLUMNS if rho[name] is not None) + ".")
    return "\n".join(lines) + "\n"


def _hexbins(path: Path, pairs: dict) -> None:
    """Predicted vs true, one hexbin panel per target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(TARGETS), figsize=(5 * len(TARGETS), 4.5))
    for axis, target in zip(axes, TARGETS, strict=True):
        predicted, truth = pairs[target]
        if predicted:
            x, y = np.concatenate(predicted), np.concatenate(truth)
            log = target == "accuracy"
            shown = (x > 0) & (y > 0) if log else np.ones(len(x), dtype=bool)  # R 0: floored
            axis.hexbin(np.log10(x[shown]) if log else x, np.log10(y[shown]) if log else y,
                        gridsize=40, bins="log", mincnt=1)
            unit = "log10 R (1/m)" if log else "fraction"
            axis.set(xlabel=f"predicted {target} ({unit})", ylabel=f"true {target} ({unit})",
                     title=f"{target}: rho {spearman(x, y):.3f} over {len(x)} points"
                     + (f" ({int((~shown).sum())} at R 0 not drawn)" if (~shown).any() else ""))
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)


def _error_map(path: Path, entry: dict, sample, predicted: np.ndarray, truth: np.ndarray) -> None:
    """Top view of one file's points: true completeness, learned and Smith, each as a rank in
    [0, 1] (what Spearman compares), and learned's rank error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import rankdata

    def rank(values):
        return (rankdata(values) - 1) / max(len(values) - 1, 1)

    order = np.argsort(sample.points[:, 2])  # higher points drawn last, as seen from above
    x, y = sample.points[order, 0], sample.points[order, 1]
    panels = [("true completeness", rank(truth)[order], "viridis"),
              (f"learned (rho {spearman(predicted, truth):.2f})", rank(predicted)[order], "viridis"),
              (f"smith (rho {spearman(sample.smith, truth):.2f})", rank(sample.smith)[order], "viridis"),
              ("learned rank error", (rank(predicted) - rank(truth))[order], "coolwarm")]
    figure, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4.8))
    for axis, (title, values, colours) in zip(axes, panels, strict=True):
        limits = (-1, 1) if colours == "coolwarm" else (0, 1)
        shown = axis.scatter(x, y, c=values, s=1.5, cmap=colours, vmin=limits[0], vmax=limits[1])
        axis.set(title=title, xlabel="x (m)", ylabel="y (m)", aspect="equal")
        figure.colorbar(shown, ax=axis, shrink=0.8, label="rank")
    figure.suptitle(f"{entry['scene']}, {entry['level']} proxy, {entry['trajectory']} flight")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    plt.close(figure)
