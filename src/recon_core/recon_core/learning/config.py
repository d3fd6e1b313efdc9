"""`recon train --config CFG`: what is trained, on what, and how long."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from recon_core.prediction.learned import NetworkConfig


@dataclass
class TrainConfig:
    """One training run; JSON {"preset": NAME, ...overrides} or a preset name selects one."""

    dataset: str = "out/sim_default"
    """Dataset directory of `recon sim generate` (manifest.json + samples/)."""
    out: str = "out/train_default"
    """Run directory: checkpoints, CSV log, learning curves, weights, model card."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Network sizes (paper section 4)."""
    phase1_levels: tuple[str, ...] = ("fine", "inter")
    """Proxy levels of phase 1 (accuracy target; paper: Fine and Inter)."""
    phase2_levels: tuple[str, ...] = ("fine", "inter", "coarse", "box")
    """Proxy levels of phase 2 (completeness target; paper: all four)."""
    phase1_epochs: int = 30
    """Epochs of phase 1."""
    phase2_epochs: int = 30
    """Epochs of phase 2."""
    completeness_loss: str = "bce"
    """"bce": binary cross entropy on the sigmoid of the output; "l1": L1 on the normalised
    fraction (the paper). Completeness labels are mostly exactly 0 or 1, and L1's optimum, the
    conditional median, ties them: on the default dataset's validation scene phase 2 with L1
    ranked below the visible-view count (README, learned predictor)."""
    batch_size: int = 256
    """Points per optimiser step."""
    learning_rate: float = 3e-4
    """AdamW learning rate (constant after a one-epoch linear warm-up)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    monotone_weight: float = 0.0
    """Weight of a penalty, in phase 2, on a completeness prediction that rises when views are
    taken away: each batch also runs with a random half of every point's views (one kept at
    least), adding max(0, logit(fewer views) - logit(all)). More images do not make a surface
    less complete, but a network trained on fixed view sets need not learn it: on the demo's
    block, the views the iterative planner added lowered the shipped network's prediction for
    47 % of the points they see (README, learned predictor); 0 = off."""
    rank_weight: float = 0.0
    """Weight of a pairwise ranking loss (RankNet's logistic loss) on each trained output,
    over the pairs of points of one sample file whose normalised targets differ by more than
    :data:`~recon_core.learning.train.RANK_MARGIN`. The evaluation scores Spearman per file
    (scene, proxy level, trajectory), and BCE and L1 also spend the network on what differs
    between files (an easy scene's higher rates), which no ranking within a file needs. With
    it, batches group points of one file within each band of view counts, so that a batch
    holds such pairs; 0 = off (and the batches as before)."""
    skip_floored_points: bool = False
    """Leave points seen by fewer than ``network.min_views`` views out of training (their
    loss and the epochs' draws): the predictors answer them 0 whatever the network says."""
    yaw_augmentation: bool = True
    """Rotate each point's tangent features by a random yaw: an exact rotation of the scene
    (prediction.features), so the network learns that North is arbitrary."""
    validation_scenes: tuple[str, ...] = ()
    """Training-split scenes held out for model selection; empty = the last training scene
    by name. With a single training scene, its last trajectory is held out instead."""
    max_points_per_epoch: int = 0
    """Points drawn per epoch (0 = all): short epochs on a large dataset."""
    max_validation_points: int = 0
    """Validation points drawn once, the same every epoch (0 = all): validating a whole
    scene each epoch costs more than the epoch on 2 cores."""
    precision: str = "auto"
    """"bf16" autocast, "fp32", or "auto" (bf16 where the CPU has AMX or AVX512-BF16, or on a GPU)."""
    device: str = "auto"
    """torch device; "auto" = the GPU when there is one."""
    threads: int = 0
    """torch CPU threads; 0 = torch's default."""
    seed: int = 0
    """Seed of initialisation, shuffling, dropout and augmentation."""


def _tiny() -> TrainConfig:
    """Minutes on 2 cores: the CI dataset, a narrow network, few epochs."""
    return TrainConfig(dataset="out/sim_tiny", out="out/train_tiny",
                       network=NetworkConfig(width=64, feedforward=128),
                       phase1_levels=("fine", "inter", "box"), phase1_epochs=4, phase2_epochs=4,
                       batch_size=64)


def _tiny_monotone() -> TrainConfig:
    """``tiny`` with the monotone penalty: a second candidate for trying scripts/retrain."""
    return dataclasses.replace(_tiny(), out="out/train_tiny_monotone", monotone_weight=1.0)


def _default() -> TrainConfig:
    """The shipped model's settings: half the paper's width and 24 short epochs, which train
    in under an hour on 2 cores (README, learned predictor, deviations)."""
    return TrainConfig(network=NetworkConfig(width=128, feedforward=256), phase1_epochs=6,
                       phase2_epochs=18, max_points_per_epoch=40_000,
                       max_validation_points=50_000, batch_size=128, learning_rate=5e-4)


def _default_monotone() -> TrainConfig:
    """``default`` with the penalty on predictions that rise when views are taken away, the
    variant compared with it when retraining (scripts/retrain)."""
    return dataclasses.replace(_default(), out="out/train_default_monotone", monotone_weight=1.0)


def _default_rank() -> TrainConfig:
    """``default`` with the ranking loss within sample files (TrainConfig.rank_weight): in the
    format-6 pre-screen (README, retraining) the one change that ranked the held-out scene
    better than ``default`` by more than a seed moves it (+0.005 to +0.010; 0.006 to 0.014
    at half the width)."""
    return dataclasses.replace(_default(), out="out/train_default_rank", rank_weight=1.0)


def _narrow() -> TrainConfig:
    """``default`` at half its width (64, feed-forward 128): in the format-6 pre-screen it
    ranked the held-out scene as well as ``default`` on both outputs (within what a seed
    moves them), trains in half the time and predicts 2.3 times as fast on 2 cores (README,
    retraining; the learned predictor's speed goal)."""
    return dataclasses.replace(_default(), out="out/train_narrow",
                               network=NetworkConfig(width=64, feedforward=128))


def _narrow_rank() -> TrainConfig:
    """``narrow`` with the ranking loss: the pre-screen's gain from that loss held at both
    widths (README, retraining)."""
    return dataclasses.replace(_narrow(), out="out/train_narrow_rank", rank_weight=1.0)


def _fast_rank() -> TrainConfig:
    """``narrow_rank`` without the views encoder (NetworkConfig.views_encoder): the token
    attends to the per-view MLP outputs directly. In the format-6 pre-screen it ranked
    completeness as ``narrow_rank`` did (two seeds each) and accuracy 0.025-0.04 lower, and
    it predicts about 3 times as fast as ``narrow`` (README, retraining)."""
    return dataclasses.replace(_narrow_rank(), out="out/train_fast_rank",
                               network=NetworkConfig(width=64, feedforward=128, views_encoder=False))


def _long_monotone() -> TrainConfig:
    """``default_monotone`` on four times as many points (twice the epochs, each twice as
    long): the shipped run saw 0.6 passes of the training points and phase 1 was still
    improving."""
    return dataclasses.replace(_default_monotone(), out="out/train_long_monotone",
                               phase1_epochs=12, phase2_epochs=36, max_points_per_epoch=80_000)


def _long_rank() -> TrainConfig:
    """``long_monotone`` with the ranking loss within sample files (TrainConfig.rank_weight):
    the one change against it, so validation says what the loss does."""
    return dataclasses.replace(_long_monotone(), out="out/train_long_rank", rank_weight=1.0)


def _paper() -> TrainConfig:
    """The paper's network sizes and 30 epochs per phase: a GPU's run, days on 2 cores."""
    return TrainConfig(out="out/train_paper")


def _images_default():
    """The shipped image branch: the default dataset, on top of the shipped spatial network."""
    from recon_core.learning.train_images import ImageTrainConfig

    return ImageTrainConfig()


def _images_tiny():
    """Minutes on 2 cores: the CI dataset, a narrow branch, a few steps."""
    from recon_core.learning.train_images import ImageTrainConfig
    from recon_core.prediction.image_branch import ImageBranchConfig

    return ImageTrainConfig(dataset="out/sim_tiny", out="out/train_images_tiny",
                            branch=ImageBranchConfig(width=64, feedforward=128),
                            pretrain_steps=20, epochs=2, max_points_per_file=500)


PRESETS: dict[str, Callable[[], object]] = {"tiny": _tiny, "tiny_monotone": _tiny_monotone,
                                            "default": _default,
                                            "default_monotone": _default_monotone,
                                            "default_rank": _default_rank, "narrow": _narrow,
                                            "narrow_rank": _narrow_rank, "fast_rank": _fast_rank,
                                            "long_monotone": _long_monotone,
                                            "long_rank": _long_rank, "paper": _paper,
                                            "images_tiny": _images_tiny,
                                            "images_default": _images_default}
"""The spatial network's runs (TrainConfig) and the image branch's (ImageTrainConfig)."""


def load_config(spec: str):
    """A TrainConfig or an ImageTrainConfig: a preset name, or a JSON file {"preset": name,
    ...field overrides} (a nested "network" or "branch" overrides only the fields it names)."""
    if spec in PRESETS:
        return PRESETS[spec]()
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--config {spec!r} is neither a preset {sorted(PRESETS)} nor a file")
    data = json.loads(path.read_text(encoding="utf-8"))
    preset = data.pop("preset", "default")
    if preset not in PRESETS:
        raise ValueError(f"{spec}: unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    base = dataclasses.asdict(PRESETS[preset]())
    for nested in ("network", "branch"):
        if isinstance(data.get(nested), dict) and nested in base:
            data[nested] = base[nested] | data[nested]
    if "branch" in base:
        return image_config_from_dict(base | data)
    return config_from_dict(base | data)


def image_config_from_dict(data: dict):
    from recon_core.learning.train_images import ImageTrainConfig
    from recon_core.prediction.image_branch import ImageBranchConfig

    data = dict(data)
    unknown = sorted(set(data) - {f.name for f in dataclasses.fields(ImageTrainConfig)})
    if unknown:
        raise ValueError(f"unknown image-branch config fields {unknown}")
    branch = dict(data.get("branch", {}))
    unknown = sorted(set(branch) - {f.name for f in dataclasses.fields(ImageBranchConfig)})
    if unknown:
        raise ValueError(f"unknown image-branch fields {unknown} under \"branch\"")
    data["branch"] = ImageBranchConfig(**branch)
    if "validation_scenes" in data:
        data["validation_scenes"] = tuple(data["validation_scenes"])
    return ImageTrainConfig(**data)


def config_from_dict(data: dict) -> TrainConfig:
    data = dict(data)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown training config fields {unknown}")
    data["network"] = NetworkConfig(**data.get("network", {}))
    for name in ("phase1_levels", "phase2_levels", "validation_scenes"):
        if name in data:
            data[name] = tuple(data[name])
    return TrainConfig(**data)
