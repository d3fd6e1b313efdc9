"""`recon sim report DIR`: plots of a generated dataset, one page per flight and a summary.

Per flight: accuracy of the reconstruction and completeness of the true surface as maps on
the scene; per sample file: label histograms and labels against the number of views, the
largest triangulation angle and the mean view distance, next to the Smith baseline.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from recon_core.metrics import spearman  # noqa: E402


def view_geometry(data) -> tuple[np.ndarray, np.ndarray]:
    """(largest angle between two visible views, mean view distance) per sample point."""
    points, views = data["points"], data["view_positions"]
    indptr, index = data["incidence_indptr"], data["incidence_views"]
    angle = np.zeros(len(points))
    distance = np.full(len(points), np.nan)
    for i in range(len(points)):
        seen = index[indptr[i]:indptr[i + 1]]
        if len(seen) == 0:
            continue
        rays = views[seen] - points[i]
        lengths = np.linalg.norm(rays, axis=1)
        distance[i] = lengths.mean()
        if len(seen) > 1:
            unit = rays / lengths[:, None]
            angle[i] = np.degrees(np.arccos(np.clip((unit @ unit.T).min(), -1.0, 1.0)))
    return angle, distance


def plot_samples(path: Path, sample_file: Path) -> dict:
    """One figure for one (scene, level, trajectory) file; returns its correlations."""
    with np.load(sample_file) as data:
        data = {key: data[key] for key in data.files}
    accuracy, completeness = data["accuracy_target"], data["completeness_target"]
    counts = data["visible_count"]
    angle, distance = view_geometry(data)
    fig, axes = plt.subplots(2, 3, figsize=(14, 8), dpi=90)
    finite = np.isfinite(accuracy)
    axes[0, 0].hist(np.log10(accuracy[finite]), bins=40, color="tab:blue")
    axes[0, 0].set_title(f"phase-1 accuracy label, log10 ({finite.sum()} of {len(accuracy)} points)")
    axes[0, 1].hist(completeness, bins=40, color="tab:green")
    axes[0, 1].set_title("phase-2 completeness label")
    points = data["points"]
    scatter = axes[0, 2].scatter(points[:, 0], points[:, 1], c=completeness, s=2, cmap="viridis",
                                 vmin=0, vmax=1)
    axes[0, 2].set_aspect("equal")
    axes[0, 2].set_title("completeness label on the proxy (top view)")
    fig.colorbar(scatter, ax=axes[0, 2])
    for ax, x, name in ((axes[1, 0], counts, "visible views"),
                        (axes[1, 1], angle, "largest triangulation angle (deg)"),
                        (axes[1, 2], distance, "mean view distance (m)")):
        ax.scatter(x, completeness, s=2, alpha=0.3)
        ax.set_xlabel(name)
        ax.set_ylabel("completeness label")
    correlations = {"smith_vs_completeness": spearman(data["smith"], completeness),
                    "visible_count_vs_completeness": spearman(counts.astype(float), completeness),
                    "smith_vs_accuracy": spearman(data["smith"], accuracy)}
    fig.suptitle(f"{sample_file.stem}: Spearman smith/completeness "
                 f"{correlations['smith_vs_completeness']:.2f}, visible count/completeness "
                 f"{correlations['visible_count_vs_completeness']:.2f}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return correlations


def plot_flight(path: Path, flight: Path, scene_dir: Path) -> dict:
    """Error maps of one reconstructed flight on its scene (top view)."""
    truth = np.load(flight / "truth.npz")
    samples = np.load(scene_dir / "truth_samples.npz")
    points = truth["points"]  # the evaluated reconstruction, cropped to the scene
    fig, axes = plt.subplots(1, 2, figsize=(13, 6), dpi=90)
    shown = np.random.default_rng(0).permutation(len(points))[:200_000]
    a = axes[0].scatter(points[shown, 0], points[shown, 1], c=truth["accuracy"][shown], s=0.5,
                        cmap="magma_r", vmin=0, vmax=0.3)
    axes[0].set_title(f"accuracy of {len(points)} reconstructed points (m)")
    fig.colorbar(a, ax=axes[0])
    truth_points = samples["positions"]
    c = axes[1].scatter(truth_points[:, 0], truth_points[:, 1], c=truth["completeness"], s=0.5,
                        cmap="magma_r", vmin=0, vmax=0.5)
    axes[1].set_title("completeness of the true surface (distance to the reconstruction, m)")
    fig.colorbar(c, ax=axes[1])
    for ax in axes:
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    accuracy = truth["accuracy"]
    return {"accuracy_p50_m": _finite_or_none(np.median(accuracy)) if len(accuracy) else None,
            "completeness_p50_m": _finite_or_none(np.median(truth["completeness"]))}


def _finite_or_none(value) -> float | None:
    """JSON has no inf: a median beyond the completeness search radius is reported as null."""
    return float(value) if np.isfinite(value) else None


def report(directory: Path) -> Path:
    """Write DIR/report/*.png and DIR/report/summary.json; returns the report folder."""
    directory = Path(directory)
    manifest = json.loads((directory / "manifest.json").read_text())
    out = directory / "report"
    out.mkdir(exist_ok=True)
    summary = {"samples": {}, "flights": {}}
    for entry in manifest["samples"]:
        sample_file = directory / entry["file"]
        summary["samples"][entry["file"]] = plot_samples(out / f"{sample_file.stem}.png", sample_file)
        flight = directory / "flights" / entry["scene"] / entry["trajectory"]
        key = f"{entry['scene']}/{entry['trajectory']}"
        if key not in summary["flights"]:
            summary["flights"][key] = plot_flight(out / f"flight_{entry['scene']}_{entry['trajectory']}.png",
                                                  flight, directory / "scenes" / entry["scene"])
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return out
