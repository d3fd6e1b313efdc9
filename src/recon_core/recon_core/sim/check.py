"""`recon sim check DIR`: is a generated dataset whole and are its labels sane?

Integrity: every sample file of the manifest exists with its checksum, its arrays agree in
length, labels lie in their ranges, no half-written file is left. Sanity: completeness labels
must rise with coverage in most files: Spearman against the visible-view count above
``min_coverage_rho``, or, where enough points are seen by fewer than two views (nothing can
triangulate them), points seen by three or more at least ``min_coverage_gain`` more complete on
average. The second form is for nadir flights: their counts span only 2-7 views and within that
range occlusion, not the count, decides (on the tiny preset the 5-7-view ground between the
houses is less complete than the 3-4-view open ground), while points seen by 0-1 views are
complete 2-7 % of the time against 40-55 % for the rest. Both splits must be present.
It also tabulates, per held-out split and trajectory, how well the two heuristic baselines
rank the true labels: the numbers a learned predictor has to beat.
"""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recon_core.metrics import spearman
from recon_core.sim.dataset import FORMAT_VERSION

REQUIRED_ARRAYS = ("points", "normals", "view_positions", "view_quaternions", "camera",
                   "incidence_indptr", "incidence_views", "accuracy_target", "completeness_target",
                   "smith", "visible_count", "image_paths")


@dataclass
class CheckResult:
    problems: list[str] = field(default_factory=list)
    """What is wrong; empty for a sound dataset."""
    files: dict[str, dict] = field(default_factory=dict)
    """Per sample file: label statistics and the baselines' rank correlations."""
    groups: dict[str, dict] = field(default_factory=dict)
    """The same, averaged per "split/level/trajectory"."""
    flights: dict[str, dict] = field(default_factory=dict)
    """Per "scene/trajectory": the flight's quality.json (precision, recall, F-score, ...)."""
    stage_seconds: dict[str, float] = field(default_factory=dict)
    """Worker seconds per stage summed over all flights (their timings.json), and the images."""

    @property
    def ok(self) -> bool:
        return not self.problems


MIN_GROUP_POINTS = 20
"""Fewest points on each side of the coverage gain for it to count."""


def _mean_of_defined(values) -> float:
    """The mean of the values that are not NaN; NaN (and no warning) when none is."""
    values = np.asarray(values, dtype=float)
    defined = values[~np.isnan(values)]
    return float(defined.mean()) if len(defined) else float("nan")


def coverage_gain(counts: np.ndarray, completeness: np.ndarray) -> float:
    """Mean completeness of points seen by 3+ views minus that of points seen by 0-1 (NaN when
    either group has fewer than MIN_GROUP_POINTS)."""
    unseen, seen = counts < 2, counts >= 3
    if unseen.sum() < MIN_GROUP_POINTS or seen.sum() < MIN_GROUP_POINTS:
        return float("nan")
    return float(completeness[seen].mean() - completeness[unseen].mean())


def _file_stats(data) -> dict:
    accuracy, completeness = data["accuracy_target"], data["completeness_target"]
    smith, counts = data["smith"], data["visible_count"].astype(float)
    return {"points": int(len(completeness)),
            "coverage_gain": coverage_gain(counts, completeness),
            "labelled_fraction": float(np.isfinite(accuracy).mean()),
            "completeness_mean": float(completeness.mean()),
            "rho_smith_completeness": spearman(smith, completeness),
            "rho_count_completeness": spearman(counts, completeness),
            "rho_smith_accuracy": spearman(smith, accuracy),
            "rho_count_accuracy": spearman(counts, accuracy)}


def _file_problems(name: str, data) -> list[str]:
    missing = [key for key in REQUIRED_ARRAYS if key not in data.files]
    if missing:
        return [f"{name}: missing arrays {missing}"]
    n = len(data["points"])
    problems = [f"{name}: {key} has {len(data[key])} entries for {n} points"
                for key in ("normals", "accuracy_target", "completeness_target", "smith", "visible_count")
                if len(data[key]) != n]
    if len(data["incidence_indptr"]) != n + 1:
        problems.append(f"{name}: incidence_indptr has {len(data['incidence_indptr'])} entries, not {n + 1}")
    if problems:
        return problems
    accuracy, completeness = data["accuracy_target"], data["completeness_target"]
    if not np.all(np.isnan(accuracy) | (accuracy > 0)):
        problems.append(f"{name}: accuracy_target must be positive or NaN (no reconstructed point)")
    if not np.all((completeness >= 0) & (completeness <= 1)):
        problems.append(f"{name}: completeness_target outside [0, 1] or NaN")
    if not np.all(np.isfinite(data["points"])) or not np.all(np.isfinite(data["smith"])):
        problems.append(f"{name}: non-finite points or Smith values")
    if np.any(np.diff(data["incidence_indptr"]) != data["visible_count"]):
        problems.append(f"{name}: visible_count disagrees with the incidence lists")
    if len(data["incidence_views"]) and data["incidence_views"].max() >= len(data["view_positions"]):
        problems.append(f"{name}: incidence refers to views that do not exist")
    return problems


def check(directory: Path, min_coverage_rho: float = 0.2, min_coverage_gain: float = 0.2,
          min_share_reacting: float = 0.8) -> CheckResult:
    """Verify the dataset in ``directory`` (see the module docstring)."""
    directory = Path(directory)
    result = CheckResult()
    manifest_path = directory / "manifest.json"
    if not manifest_path.exists():
        result.problems.append(f"{manifest_path} is missing: the run has not finished "
                               "(`recon sim generate` resumes it)")
        return result
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("format_version") != FORMAT_VERSION:
        result.problems.append(f"the dataset is format {manifest.get('format_version')}; this code "
                               f"makes and trains on format {FORMAT_VERSION} (sim/dataset.py)")
    result.problems += [f"half-written file left behind: {p.relative_to(directory)}"
                        for p in sorted(directory.rglob("*.partial.npz"))]
    grouped: dict[str, list[dict]] = defaultdict(list)
    for entry in manifest["samples"]:
        path = directory / entry["file"]
        if not path.exists():
            result.problems.append(f"{entry['file']}: missing")
            continue
        if hashlib.sha256(path.read_bytes()).hexdigest() != entry["sha256"]:
            result.problems.append(f"{entry['file']}: checksum differs from the manifest")
            continue
        with np.load(path) as data:
            problems = _file_problems(entry["file"], data)
            result.problems += problems
            if problems:
                continue
            stats = _file_stats(data)
        result.files[entry["file"]] = stats
        flight = f"{entry['scene']}/{entry['trajectory']}"
        quality = directory / "flights" / flight / "quality.json"
        if flight not in result.flights:
            if quality.exists():
                result.flights[flight] = json.loads(quality.read_text())
            else:
                result.problems.append(f"flights/{flight}/quality.json: missing")
        grouped[f"{entry['split']}/{entry['level']}/{entry['trajectory']}"].append(stats)
    splits = {entry["split"] for entry in manifest["samples"]}
    held_out = manifest["config"].get("test_families") or manifest["config"].get("test_scenes")
    if manifest["samples"] and held_out and splits != {"train", "test"}:
        result.problems.append(f"splits present: {sorted(splits)}; expected train and test")
    rhos = np.array([s["rho_count_completeness"] for s in result.files.values()])
    gains = np.array([s["coverage_gain"] for s in result.files.values()])
    reacts = ((np.nan_to_num(rhos, nan=-1.0) > min_coverage_rho)
              | (np.nan_to_num(gains, nan=-1.0) > min_coverage_gain))
    reacting = float(np.mean(reacts)) if len(reacts) else 0.0
    if reacting < min_share_reacting:
        result.problems.append(
            f"completeness rises with the number of views in only {reacting:.0%} of the files "
            f"(Spearman > {min_coverage_rho} or 3+ views {min_coverage_gain} more complete than 0-1; "
            f"expected {min_share_reacting:.0%})")
    result.stage_seconds = stage_totals(directory)
    for key, members in sorted(grouped.items()):
        result.groups[key] = {name: _mean_of_defined([m[name] for m in members])
                              for name in members[0] if name != "points"}
        result.groups[key]["files"] = len(members)
    return result


def stage_totals(directory: Path) -> dict[str, float]:
    """Sum of every flight's timings.json (pre-flights included): seconds per stage
    (reconstruct_* split "reconstruct"), images rendered and points evaluated."""
    totals: dict[str, float] = defaultdict(float)
    for path in sorted(Path(directory).glob("flights/*/*/timings.json")):
        for key, value in json.loads(path.read_text()).items():
            totals[key] += value
    return dict(totals)


def format_table(result: CheckResult) -> str:
    """The per-group statistics as a fixed-width table."""
    header = (f"{'split/level/trajectory':<34}{'files':>6}{'labelled':>10}{'complete':>10}"
              f"{'Smith-C':>9}{'count-C':>9}{'Smith-A':>9}{'count-A':>9}")
    lines = [header, "-" * len(header)]
    for key, g in result.groups.items():
        lines.append(f"{key:<34}{g['files']:>6}{g['labelled_fraction']:>10.2f}{g['completeness_mean']:>10.2f}"
                     f"{g['rho_smith_completeness']:>9.2f}{g['rho_count_completeness']:>9.2f}"
                     f"{g['rho_smith_accuracy']:>9.2f}{g['rho_count_accuracy']:>9.2f}")
    lines.append("labelled: share of points with a phase-1 label; complete: mean phase-2 label; "
                 "X-C / X-A: Spearman of baseline X with the completeness / accuracy label")
    return "\n".join(lines)
