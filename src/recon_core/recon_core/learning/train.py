"""The two training phases of the paper (section 4.3) for the spatial network.

Phase 1: Fine and Inter proxies, the accuracy target. Phase 2: all four proxy levels, the
completeness target; the phase-1 accuracy loss stays on (on the phase-1 points) so the one
network keeps serving both outputs. Accuracy takes L1 on its normalised log (the paper; R = 1 /
mean error spans two decades); completeness takes binary cross entropy by default, L1 on the
normalised fraction as in the paper on request (TrainConfig.completeness_loss says why).

Splits are by scene: the manifest's "test" files are never read here; validation is a
held-out training scene, and each phase keeps its epoch of best validation Spearman (mean over
the validation files). Every epoch writes a checkpoint, so a run resumes where it stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from recon_core.learning.config import TrainConfig, config_from_dict
from recon_core.learning.tables import PointTable, build_table, manifest_hash, read_manifest
from recon_core.machine import describe_machine
from recon_core.metrics import spearman
from recon_core.prediction.features import FEATURE_VERSION, TANGENT_FEATURES
from recon_core.prediction.learned import (
    TARGETS,
    SpatialNet,
    TargetScale,
    bf16_is_fast,
    floored_logits,
    resolve_device,
    save_payload,
    save_weights,
)

CHECKPOINT = "checkpoint_last.pt"
WEIGHTS = "learned.pt"
MODEL_CARD = "learned.md"
LOG_CSV = "training_log.csv"
CURVES_PNG = "learning_curves.png"


@dataclass
class Phase:
    name: str
    target: str
    levels: tuple[str, ...]
    epochs: int


@dataclass
class Splits:
    train: list[dict]
    validation: list[dict]
    test: list[dict]
    note: str
    """How validation was chosen (scene, or the single-scene trajectory fallback)."""


def split_entries(manifest: dict, config: TrainConfig) -> Splits:
    """Train / validation / test manifest entries (validation held out by scene)."""
    entries = manifest["samples"]
    test = [e for e in entries if e["split"] == "test"]
    train = [e for e in entries if e["split"] == "train"]
    scenes = sorted({e["scene"] for e in train})
    if not scenes:
        raise ValueError("the dataset has no training files")
    held_out = set(config.validation_scenes) or ({scenes[-1]} if len(scenes) > 1 else set())
    missing = held_out - set(scenes)
    if missing:
        raise ValueError(f"validation scenes {sorted(missing)} are not training scenes {scenes}")
    if held_out:
        note = f"validation scenes {sorted(held_out)}"
        validation = [e for e in train if e["scene"] in held_out]
    else:
        trajectory = sorted({e["trajectory"] for e in train})[-1]
        note = (f"one training scene ({scenes[0]}): validation is its trajectory "
                f"{trajectory!r}, not a held-out scene")
        validation = [e for e in train if e["trajectory"] == trajectory]
    kept = [e for e in train if e not in validation]
    if not kept:
        raise ValueError("no training files are left after holding out validation")
    return Splits(kept, validation, test, note)


def _phases(config: TrainConfig) -> list[Phase]:
    return [Phase("phase1", "accuracy", config.phase1_levels, config.phase1_epochs),
            Phase("phase2", "completeness", config.phase2_levels, config.phase2_epochs)]


def _level_mask(table: PointTable, levels: tuple[str, ...]) -> torch.Tensor:
    wanted = torch.tensor([e["level"] in levels for e in table.files], dtype=torch.bool)
    return wanted[table.file_id]


def target_scales(table: PointTable, config: TrainConfig) -> dict[str, TargetScale]:
    """Each target's normalisation from the training points of its phase."""
    accuracy = table.accuracy[_level_mask(table, config.phase1_levels)].double().numpy()
    log_accuracy = np.log(accuracy[np.isfinite(accuracy)])
    completeness = table.completeness[_level_mask(table, config.phase2_levels)].double().numpy()
    if len(log_accuracy) < 2 or len(completeness) < 2:
        raise ValueError("too few labelled training points for the target normalisation")
    return {"accuracy": TargetScale("log", float(log_accuracy.mean()),
                                    float(max(log_accuracy.std(), 1e-6))),
            "completeness": TargetScale("logistic") if config.completeness_loss == "bce" else
            TargetScale("identity", float(completeness.mean()), float(max(completeness.std(), 1e-6)))}


def _normalised_targets(table: PointTable, scales: dict[str, TargetScale]) -> torch.Tensor:
    columns = [scales["accuracy"].encode(table.accuracy.double().numpy()),
               scales["completeness"].encode(table.completeness.double().numpy())]
    return torch.from_numpy(np.stack(columns, axis=1).astype(np.float32))


def _batches(counts: torch.Tensor, points: torch.Tensor, batch_size: int,
             rng: np.random.Generator, file_id: torch.Tensor | None = None) -> list[torch.Tensor]:
    """Shuffled batches of points of similar view counts (little padding). With ``file_id``
    (TrainConfig.rank_weight), the points of each band of 8 view counts are grouped by sample
    file, so a batch holds many pairs of one file for the ranking loss."""
    jitter = rng.uniform(0, 4, size=len(points))
    key = counts[points].numpy() + jitter
    if file_id is None:
        order = points[np.argsort(key, kind="stable")]
    else:
        order = points[np.lexsort((key, file_id[points].numpy(), np.floor(key / 8)))]
    batches = list(torch.split(order, batch_size))
    return [batches[i] for i in rng.permutation(len(batches))]


RANK_MARGIN = 0.05
"""Normalised-target difference below which a pair is not ranked (TrainConfig.rank_weight):
completeness fractions that differ less, or accuracies within 5 % of a standard deviation of
the log, are ties within the labels' noise."""


def rank_loss(scores: torch.Tensor, targets: torch.Tensor, file_id: torch.Tensor) -> torch.Tensor:
    """RankNet's logistic loss, mean over the ordered pairs (i, j) of one file with
    targets[i] > targets[j] + RANK_MARGIN of softplus(scores[j] - scores[i]); 0 without such
    pairs. Pairs of different files are left out: Spearman is scored per file."""
    higher = (targets[:, None] > targets[None, :] + RANK_MARGIN) & (file_id[:, None] == file_id[None, :])
    if not bool(higher.any()):
        return scores.sum() * 0
    return F.softplus(scores[None, :] - scores[:, None])[higher].mean()


def _rank_losses(outputs: torch.Tensor, targets: torch.Tensor, file_id: torch.Tensor, phase: Phase,
                 accuracy_points: torch.Tensor) -> torch.Tensor:
    """:func:`rank_loss` of each output the phase trains: accuracy on its labelled points,
    and completeness in phase 2."""
    column = TARGETS.index("accuracy")
    loss = rank_loss(outputs[accuracy_points, column], targets[accuracy_points, column],
                     file_id[accuracy_points])
    if phase.target == "completeness":
        column = TARGETS.index("completeness")
        loss = loss + rank_loss(outputs[:, column], targets[:, column], file_id)
    return loss


def _rotate_yaw(features: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    angle = torch.rand(len(features), 1, generator=generator) * (2 * np.pi)
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = features[..., TANGENT_FEATURES[0]], features[..., TANGENT_FEATURES[1]]
    features = features.clone()
    features[..., TANGENT_FEATURES[0]] = cos * x - sin * y
    features[..., TANGENT_FEATURES[1]] = sin * x + cos * y
    return features


def fewer_views(valid: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A random half of each point's views (TrainConfig.monotone_weight), the first always
    kept, so a point that had views keeps one."""
    kept = valid & (torch.rand(valid.shape, generator=generator) < 0.5)
    first = torch.argmax(valid.to(torch.int8), dim=1)
    rows = torch.nonzero(valid.any(dim=1)).squeeze(1)
    kept[rows, first[rows]] = True
    return kept


def _use_bf16(config: TrainConfig, device: str) -> bool:
    if config.precision == "auto":
        return bf16_is_fast(device)
    if config.precision not in ("bf16", "fp32"):
        raise ValueError(f"precision must be auto, bf16 or fp32, got {config.precision!r}")
    return config.precision == "bf16"


def predict_table(net: SpatialNet, table: PointTable, device: str, bf16: bool,
                  batch_size: int = 1024, fewer_views_seed: int | None = None) -> np.ndarray:
    """Normalised outputs (N, targets) of every point of a table; with ``fewer_views_seed``,
    from a seeded random half of each point's views (:func:`fewer_views`)."""
    net.eval()
    out = np.zeros((len(table), len(TARGETS)), dtype=np.float32)
    order = torch.argsort(table.counts)
    generator = torch.Generator().manual_seed(fewer_views_seed or 0)
    with torch.inference_mode(), torch.autocast(device.split(":")[0], torch.bfloat16,
                                                enabled=bf16):
        for points in torch.split(order, batch_size):
            features, valid = table.batch(points)
            if fewer_views_seed is not None:
                valid = fewer_views(valid, generator)
            out[points.numpy()] = net(features.to(device), valid.to(device)).float().cpu().numpy()
    return out


def rises_with_fewer_views(net: SpatialNet, table: PointTable, outputs: np.ndarray,
                           points: np.ndarray, device: str, bf16: bool, seed: int) -> float:
    """Share of ``points`` whose completeness logit rises by more than 0.05 when half their
    views are taken away (what TrainConfig.monotone_weight penalises)."""
    fewer = predict_table(net, table, device, bf16, fewer_views_seed=seed)
    column = TARGETS.index("completeness")
    return float(np.mean(fewer[points, column] > outputs[points, column] + 0.05)) if len(points) else 0.0


def validation_scores(outputs: np.ndarray, table: PointTable, phase: Phase, min_views: int) -> dict:
    """Mean over the validation files of the phase's levels: Spearman of the phase's output
    (floored below ``min_views`` views, as the predictors answer), and of the Smith-free
    visible count, against the true target."""
    column = TARGETS.index(phase.target)
    truth = (table.accuracy if phase.target == "accuracy" else table.completeness).numpy()
    counts = table.counts.numpy().astype(float)
    learned, visible = [], []
    for index, entry in enumerate(table.files):
        if entry["level"] not in phase.levels:
            continue
        points = table.file_points(index).numpy()
        learned.append(spearman(floored_logits(outputs[points, column], counts[points], min_views),
                                truth[points]))
        visible.append(spearman(counts[points], truth[points]))
    return {"val_spearman": float(np.nanmean(learned)) if learned else float("nan"),
            "val_visible_count_spearman": float(np.nanmean(visible)) if visible else float("nan")}


def selection_score(scores: dict) -> float:
    """What an epoch is kept by: its phase's validation Spearman, and in phase 2 the mean of
    the completeness and the accuracy output's (both ship from the epoch kept; the accuracy
    alone would go unvalidated through the 18 epochs that fine-tune the shared network)."""
    both = [scores["val_spearman"], scores["val_accuracy_spearman"]]
    finite = [value for value in both if np.isfinite(value)]
    return float(np.mean(finite)) if finite else float("nan")


def _loss(outputs: torch.Tensor, targets: torch.Tensor, phase: Phase,
          accuracy_points: torch.Tensor, completeness_loss: str) -> torch.Tensor:
    """L1 of the accuracy; in phase 2 plus the completeness loss (``completeness_loss``:
    "bce" or "l1"), the accuracy staying on for the phase-1 points."""
    accuracy = F.l1_loss(outputs[accuracy_points, 0], targets[accuracy_points, 0]) \
        if accuracy_points.any() else outputs.sum() * 0
    if phase.target == "accuracy":
        return accuracy
    if completeness_loss == "bce":
        return F.binary_cross_entropy_with_logits(outputs[:, 1], targets[:, 1]) + accuracy
    return F.l1_loss(outputs[:, 1], targets[:, 1]) + accuracy


def _phase_points(table: PointTable, phase: Phase, config: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Points a phase trains on, and which of them carry the accuracy loss."""
    trained = torch.ones(len(table), dtype=torch.bool)
    if config.skip_floored_points:
        trained = table.counts >= config.network.min_views
    accuracy_points = _level_mask(table, config.phase1_levels) & torch.isfinite(table.accuracy) & trained
    if phase.target == "accuracy":
        return torch.nonzero(accuracy_points).ravel(), accuracy_points
    return torch.nonzero(_level_mask(table, phase.levels) & trained).ravel(), accuracy_points


def _resumable_part(config: TrainConfig, manifest: dict) -> dict:
    """What must match for a checkpoint to be continued (epoch counts may grow): the
    configuration, the dataset's content (a dataset regenerated at the same path is another
    one) and the feature version the tables were computed with."""
    data = json.loads(json.dumps(dataclasses.asdict(config)))
    for name in ("phase1_epochs", "phase2_epochs", "out", "threads", "device"):
        data.pop(name)
    return {**data, "manifest_sha256": manifest_hash(manifest), "feature_version": FEATURE_VERSION}


def write_rows_csv(path: Path, rows: list[dict]) -> None:
    """A training log as CSV, with every row's columns: a run resumed from an older
    checkpoint has rows without the newer ones (left empty there)."""
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
        writer.writeheader()
        writer.writerows(rows)


def write_log(out: Path, history: list[dict]) -> None:
    if not history:
        return
    write_rows_csv(out / LOG_CSV, history)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (losses, ranks) = plt.subplots(1, 2, figsize=(10, 4))
    for phase in dict.fromkeys(row["phase"] for row in history):
        rows = [r for r in history if r["phase"] == phase]
        steps = [r["step"] for r in rows]
        losses.plot(steps, [r["train_loss"] for r in rows], label=f"{phase} train")
        losses.plot(steps, [r["val_loss"] for r in rows], "--", label=f"{phase} validation")
        ranks.plot(steps, [r["val_spearman"] for r in rows], label=f"{phase} learned")
        ranks.plot(steps, [r["val_visible_count_spearman"] for r in rows], ":",
                   label=f"{phase} visible count")
    losses.set(xlabel="epoch", ylabel="loss (L1 of the accuracy; phase 2 adds the completeness loss)",
               title="loss")
    ranks.set(xlabel="epoch", ylabel="Spearman", title="validation rank correlation")
    losses.legend(fontsize=8)
    ranks.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out / CURVES_PNG, dpi=100)
    plt.close(figure)


def train(config: TrainConfig, resume: bool = True, command: str = "") -> dict:
    """Run (or resume) both phases; writes the weights and the model card into config.out."""
    if config.completeness_loss not in ("bce", "l1"):
        raise ValueError(f"completeness_loss must be bce or l1, got {config.completeness_loss!r}")
    if not (np.isfinite(config.rank_weight) and config.rank_weight >= 0):
        raise ValueError(f"rank_weight must be finite and >= 0, got {config.rank_weight!r}")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(config.device)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    bf16 = _use_bf16(config, device)
    manifest = read_manifest(Path(config.dataset))
    splits = split_entries(manifest, config)
    levels = set(config.phase1_levels) | set(config.phase2_levels)
    cap = config.network.max_views
    train_table = build_table(Path(config.dataset), [e for e in splits.train if e["level"] in levels],
                              cap, out / "cache")
    val_table = build_table(Path(config.dataset),
                            [e for e in splits.validation if e["level"] in levels], cap, out / "cache")
    if 0 < config.max_validation_points < len(val_table):
        drawn = np.random.default_rng([config.seed, 99]).choice(len(val_table),
                                                                config.max_validation_points, replace=False)
        val_table = val_table.subset(torch.from_numpy(np.sort(drawn)))
    scales = target_scales(train_table, config)
    train_targets = _normalised_targets(train_table, scales)
    val_targets = _normalised_targets(val_table, scales)

    torch.manual_seed(config.seed)
    net = SpatialNet(config.network).to(device)
    features = train_table.features.float()
    net.feature_mean.copy_(features.mean(0).to(device))
    net.feature_std.copy_(features.std(0).clamp_min(1e-6).to(device))
    del features

    state = {"phase": 0, "epoch": 0, "history": [], "best_score": -np.inf, "best_model": None,
             "optimizer": None, "elapsed_s": 0.0, "config": _resumable_part(config, manifest)}
    checkpoint = out / CHECKPOINT
    if resume and checkpoint.is_file():
        try:
            stored = torch.load(checkpoint, map_location=device, weights_only=True)
        except Exception as error:  # torch raises many types for a damaged file
            raise ValueError(f"{checkpoint} cannot be read ({type(error).__name__}); use --no-resume "
                             "to start over") from None
        if stored["config"] != state["config"]:
            differing = sorted(k for k in set(stored["config"]) | set(state["config"])
                               if stored["config"].get(k) != state["config"].get(k))
            raise ValueError(f"{checkpoint} belongs to another configuration or dataset (differing: "
                             f"{', '.join(differing)}); use another --out or --no-resume")
        state = stored
        net.load_state_dict(state["model"])

    started = time.perf_counter() - state["elapsed_s"]
    for phase_index, phase in enumerate(_phases(config)):
        if phase_index < state["phase"]:
            continue
        points, accuracy_points = _phase_points(train_table, phase, config)
        _, val_accuracy_points = _phase_points(val_table, phase, config)
        if len(points) == 0:
            raise ValueError(f"{phase.name}: no training points on levels {phase.levels}")
        optimizer = torch.optim.AdamW(net.parameters(), lr=config.learning_rate,
                                      weight_decay=config.weight_decay)
        if state["optimizer"] is not None and state["epoch"] > 0:
            optimizer.load_state_dict(state["optimizer"])
        for epoch in range(state["epoch"], phase.epochs):
            epoch_started = time.perf_counter()
            rng = np.random.default_rng([config.seed, phase_index, epoch])
            generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
            torch.manual_seed(int(rng.integers(2**31)))
            epoch_points = points
            if 0 < config.max_points_per_epoch < len(points):
                epoch_points = points[rng.choice(len(points), config.max_points_per_epoch,
                                                 replace=False)]
            batches = _batches(train_table.counts, epoch_points, config.batch_size, rng,
                               train_table.file_id if config.rank_weight else None)
            net.train()
            total, seen = 0.0, 0
            for step, batch in enumerate(tqdm(batches, desc=f"{phase.name} epoch {epoch + 1}/"
                                                           f"{phase.epochs}", leave=False)):
                warmup = min(1.0, (step + 1) / len(batches)) if epoch == 0 else 1.0
                for group in optimizer.param_groups:
                    group["lr"] = config.learning_rate * warmup
                features, valid = train_table.batch(batch)
                if config.yaw_augmentation:
                    features = _rotate_yaw(features, generator)
                with torch.autocast(device.split(":")[0], torch.bfloat16, enabled=bf16):
                    outputs = net(features.to(device), valid.to(device))
                loss = _loss(outputs.float(), train_targets[batch].to(device), phase,
                             accuracy_points[batch].to(device), config.completeness_loss)
                if config.rank_weight:
                    loss = loss + config.rank_weight * _rank_losses(
                        outputs.float(), train_targets[batch].to(device),
                        train_table.file_id[batch].to(device), phase, accuracy_points[batch].to(device))
                if config.monotone_weight and phase.target == "completeness":
                    fewer = fewer_views(valid, generator)
                    with torch.autocast(device.split(":")[0], torch.bfloat16, enabled=bf16):
                        subset = net(features.to(device), fewer.to(device))
                    loss = loss + config.monotone_weight * F.relu(
                        subset[:, 1].float() - outputs[:, 1].float()).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(batch)
                seen += len(batch)
            train_seconds = time.perf_counter() - epoch_started
            outputs = predict_table(net, val_table, device, bf16)
            val_points, _ = _phase_points(val_table, phase, config)
            val_loss = float(_loss(torch.from_numpy(outputs[val_points]), val_targets[val_points],
                                   phase, val_accuracy_points[val_points], config.completeness_loss))
            min_views = config.network.min_views
            scores = validation_scores(outputs, val_table, phase, min_views)
            # Phase 2 trains the accuracy output on, and the epoch kept ships both outputs.
            scores["val_accuracy_spearman"] = scores["val_spearman"] if phase.target == "accuracy" \
                else validation_scores(outputs, val_table, _phases(config)[0], min_views)["val_spearman"]
            scores["val_rises_with_fewer_views"] = rises_with_fewer_views(
                net, val_table, outputs, val_points.numpy(), device, bf16, config.seed) \
                if phase.target == "completeness" else float("nan")
            row = {"phase": phase.name, "epoch": epoch + 1, "step": len(state["history"]) + 1,
                   "train_loss": total / max(seen, 1), "val_loss": val_loss, **scores,
                   "epoch_seconds": time.perf_counter() - epoch_started,
                   "train_points_per_s": seen / max(train_seconds, 1e-9)}
            state["history"].append(row)
            score = selection_score(scores)
            if np.isfinite(score) and score > state["best_score"] or state["best_model"] is None:
                state["best_score"] = float(score) if np.isfinite(score) else -np.inf
                state["best_model"] = {k: v.detach().clone() for k, v in net.state_dict().items()}
                state["best_epoch"] = epoch + 1
                state["best_scores"] = {"val_spearman": scores["val_spearman"],
                                        "val_accuracy_spearman": scores["val_accuracy_spearman"]}
            state.update(epoch=epoch + 1, model=net.state_dict(),
                         optimizer=optimizer.state_dict(),
                         elapsed_s=time.perf_counter() - started)
            save_payload(out / CHECKPOINT, state)
            write_log(out, state["history"])
            tqdm.write(f"{phase.name} epoch {epoch + 1}: train {row['train_loss']:.4f}, "
                       f"validation {val_loss:.4f}, Spearman {scores['val_spearman']:.3f}"
                       + ("" if phase.target == "accuracy" else
                          f" (accuracy output {scores['val_accuracy_spearman']:.3f})"))
        net.load_state_dict(state["best_model"])  # the phase's best epoch goes on
        state.setdefault("phase_results", {})[phase.name] = {
            "best_epoch": state.get("best_epoch", 0),
            # A checkpoint from before both scores were kept holds only the phase's own.
            **state.get("best_scores", {"val_spearman": state["best_score"],
                                        "val_accuracy_spearman": float("nan")})}
        state.update(phase=phase_index + 1, epoch=0, optimizer=None, best_score=-np.inf,
                     best_model=None, model=net.state_dict())
        save_payload(out / CHECKPOINT, state)

    elapsed = time.perf_counter() - started
    epochs = len(state["history"])
    record = {
        "manifest_sha256": manifest_hash(manifest), "dataset": str(config.dataset),
        "feature_version": FEATURE_VERSION,
        "train_scenes": sorted({e["scene"] for e in splits.train}),
        "validation": splits.note,
        "validation_scenes": sorted({e["scene"] for e in splits.validation}),
        "test_scenes": sorted({e["scene"] for e in splits.test}),
        # The labels' visibility range (a dataset the simulation lab made records it).
        "max_range_m": manifest.get("config", {}).get("max_range"),
        "phases": state.get("phase_results", {}),
        "epochs": epochs, "seconds": elapsed, "epochs_per_hour": epochs / max(elapsed, 1e-9) * 3600,
        "precision": "bf16" if bf16 else "fp32", "device": device,
        "threads": torch.get_num_threads(), "machine": describe_machine(),
        "torch": str(torch.__version__), "command": command,
        "config": json.dumps(dataclasses.asdict(config)),
    }
    save_weights(out / WEIGHTS, net, scales, record)
    write_model_card(out / MODEL_CARD, record, state["history"])
    return record


def write_model_card(path: Path, record: dict, history: list[dict]) -> None:
    config = config_from_dict(json.loads(record["config"]))
    phases = "\n".join(f"| {name} | {r['best_epoch']} | {r['val_spearman']:.3f} | "
                       f"{r.get('val_accuracy_spearman', float('nan')):.3f} |"
                       for name, r in record["phases"].items())
    last = {row["phase"]: row for row in history}
    baselines = "\n".join(f"| {name} | {row['val_visible_count_spearman']:.3f} |"
                          for name, row in last.items())
    net = config.network
    network = (f"width {net.width}, {net.heads} heads, feed-forward {net.feedforward}, "
               f"dropout {net.dropout}, at most {net.max_views} views, "
               f"{'with' if net.views_encoder else 'without'} the views encoder, "
               f"points under {net.min_views} views answered 0")
    timing = (f"{record['seconds'] / 60:.1f} min, {record['epochs']} epochs "
              f"({record['epochs_per_hour']:.1f} epochs/hour)")
    machine = (f"{record['machine']}, torch {record['torch']}, {record['device']}, "
               f"{record['threads']} threads, {record['precision']}")
    path.write_text(f"""# Model card: learned reconstructability (spatial network)

Weights: `{WEIGHTS}` (torch.load(weights_only=True)), feature version {record['feature_version']}.

| | |
|---|---|
| dataset | `{record['dataset']}`, manifest hash `{record['manifest_sha256']}` |
| training scenes | {', '.join(record['train_scenes'])} |
| validation | {record['validation']} |
| test scenes (never read in training) | {', '.join(record['test_scenes']) or 'none'} |
| network | {network} |
| command | `{record['command']}` |
| time | {timing} |
| machine | {machine} |

Validation Spearman of the epoch kept, per phase: of the phase's output (phase 1: accuracy,
phase 2: completeness) and of the accuracy output. Phase 2 keeps the epoch with the best
mean of the two, so the shipped accuracy output is the phase-2 one:

| phase | epoch | learned, the phase's output | learned, accuracy output |
|---|---|---|---|
{phases}

The visible-view count on the same validation files:

| phase | visible count |
|---|---|
{baselines}

Test-split numbers come from `recon eval predictor --dataset DIR --weights {WEIGHTS}`.
""", encoding="utf-8")
