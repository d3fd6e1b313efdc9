"""The learned reconstructability predictor (paper section 4): network, weights file, inference.

Spatial network, as in the authors' code: a per-view MLP (features -> 256 -> 256 -> 256), a
transformer encoder over the point's views, a learnable token prepended, a second encoder, and
a head 256 -> 256 -> one output per target on the token. The attention is written with
F.scaled_dot_product_attention and an additive padding mask: on the 2-core build machine that
ran 4 % faster in fp32 and 25 % faster with bf16 weights than nn.TransformerEncoderLayer with a
key padding mask (paper-sized net, K = 30, batch 2048).

NetworkConfig.views_encoder false drops the first encoder (the token attends to the per-view
MLP outputs directly), and points seen by fewer than NetworkConfig.min_views views are
answered 0 without the network (floor_few_views), both deviations measured in the README.

A point sees a variable number of views; a batch pads them to its largest count and masks the
padding. At most ``max_views`` (100, the paper's cap) views enter the network: a point seen by
more keeps an evenly strided subset of its views in flight order (view_slots), which keeps the
spread of the flight; a tensor with more slots than the cap is an error.

The weights file is a plain dict of tensors and numbers (torch.load(weights_only=True)):
network configuration, the feature version and input normalisation, each target's
normalisation, the state dict and a free-form training record.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from recon_core.atomic_files import atomic_path
from recon_core.geometry.camera import ViewSet
from recon_core.geometry.visibility import Visibility
from recon_core.prediction.features import (
    FEATURE_NAMES,
    FEATURE_VERSION,
    NUM_FEATURES,
    point_view_features,
)

WEIGHTS_FORMAT = "recon_core.learned"
WEIGHTS_FORMAT_VERSION = 3
"""2: the token takes the view-count embedding (NetworkConfig.view_count_input). 3: the
network records min_views and views_encoder; format-2 files load as they were trained, every
point answered by the network (min_views 0) and with the views encoder."""
READABLE_FORMAT_VERSIONS = (2, 3)
TARGETS = ("accuracy", "completeness")
"""Outputs of the spatial network: phase-1 accuracy R (1/m, higher is better) and the
phase-2 completeness fraction in [0, 1]."""


MIN_RECONSTRUCTED_VIEWS = 3
"""Fewest views of a point that the simulation lab's reconstruction chain can reconstruct: it
keeps a dense point only where two stereo pairs agree (ReconstructionConfig.min_pairs_per_point
= 2), and two pairs take three images. In the format-6 labels (downtown_0/1, residential_0)
points with 0, 1 and 2 visible views have a mean completeness of 0.003, 0.012 and 0.044 (what
they have comes from the proxy's visibility differing from the true scene's), 3 views 0.264."""


def floor_few_views(values: np.ndarray, counts: np.ndarray, min_views: int,
                    floor: float = 0.0) -> np.ndarray:
    """``values`` with ``floor`` where a point has fewer than ``min_views`` views. A network
    answers such points with small values that all differ, while their labels tie at 0; the
    tie is exact knowledge of the chain, and ranking them among each other only adds noise
    (README, learned predictor, says what it adds)."""
    values = np.array(values, dtype=np.float64)
    values[np.asarray(counts) < min_views] = floor
    return values


def answered_points(visibility: Visibility, min_views: int) -> np.ndarray:
    """Indices of the points the network answers: those with at least ``min_views`` views
    (the others are floored, so a predictor need not run the network on them)."""
    return np.nonzero(visibility.counts() >= min_views)[0]


def floored_logits(logits: np.ndarray, counts: np.ndarray, min_views: int) -> np.ndarray:
    """Network outputs as validation ranks them, like the predictors answer: points with
    fewer than ``min_views`` views tie below every other (floor_few_views in the outputs' scale)."""
    floor = float(np.min(logits)) - 1.0 if len(logits) else 0.0
    return floor_few_views(logits, counts, min_views, floor)


class LearnedModelError(ValueError):
    """A weights file that cannot be used: missing, unreadable, or for other features."""


@dataclass
class NetworkConfig:
    """Sizes of the spatial network (paper section 4 and the authors' code)."""

    num_features: int = NUM_FEATURES
    """Per-view input features (prediction.features)."""
    width: int = 256
    """Width of the per-view MLP, the token and the encoders."""
    heads: int = 2
    """Attention heads per encoder."""
    feedforward: int = 512
    """Hidden width of each encoder's feed-forward block."""
    dropout: float = 0.2
    """Dropout in the encoders (training only)."""
    max_views: int = 100
    """Most views of one point the network takes (more are subsampled by view_slots)."""
    view_count_input: bool = True
    """Add an embedding of log(1 + views) to the token. Attention averages over the views, so
    without it the network cannot tell 3 views from 30 alike ones, which is what completeness
    follows most (a deviation from the paper; README, learned predictor)."""
    views_encoder: bool = True
    """The encoder over the point's views before the token's (the paper's); False lets the
    token attend to the per-view MLP outputs directly, with no view-to-view attention."""
    min_views: int = MIN_RECONSTRUCTED_VIEWS
    """Points seen by fewer views are answered 0 (floor_few_views) instead of by the network;
    0 answers every point from the network (weights written before this field existed)."""


@dataclass
class TargetScale:
    """How a target is mapped to the network's output: z = (transform(y) - mean) / std."""

    transform: str
    """"log" (accuracy R spans decades), "identity" (a fraction regressed as it is) or
    "logistic" (a fraction as the sigmoid of the output: completeness trained by binary cross
    entropy, whose optimum is the conditional mean)."""
    mean: float = 0.0
    std: float = 1.0

    def encode(self, values: np.ndarray) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        if self.transform == "logistic":
            return values  # the target of the cross entropy itself
        if self.transform == "log":
            values = np.log(np.maximum(values, 1e-12))
        return (values - self.mean) / self.std

    def decode(self, z: np.ndarray) -> np.ndarray:
        if self.transform == "logistic":
            return 1.0 / (1.0 + np.exp(-np.asarray(z, dtype=np.float64)))
        values = np.asarray(z, dtype=np.float64) * self.std + self.mean
        if self.transform == "log":
            return np.exp(values)
        return np.clip(values, 0.0, 1.0)


class EncoderLayer(nn.Module):
    """Post-norm transformer encoder layer (as nn.TransformerEncoderLayer, ReLU) on SDPA."""

    def __init__(self, width: int, heads: int, feedforward: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.ff_in, self.ff_out = nn.Linear(width, feedforward), nn.Linear(feedforward, width)
        self.norm_attention, self.norm_ff = nn.LayerNorm(width), nn.LayerNorm(width)

    def forward(self, x: torch.Tensor, key_bias: torch.Tensor, queries: int | None = None) -> torch.Tensor:
        """x (B, K, W); key_bias (B, 1, 1, K): 0 for real slots, -inf for padding. With
        ``queries`` only the first that many slots' outputs are computed, (B, queries, W): the
        same values, since a slot's output depends on the others only through their keys and
        values. The token encoder needs its token's alone, which saves it three quarters of
        its work."""
        batch, slots, width = x.shape
        head_width, drop = width // self.heads, (self.dropout if self.training else 0.0)
        if queries is None:
            q, k, v = self.qkv(x).view(batch, slots, 3, self.heads, head_width).permute(2, 0, 3, 1, 4)
        else:
            q_weight, kv_weight = self.qkv.weight.split([width, 2 * width])
            q_bias, kv_bias = self.qkv.bias.split([width, 2 * width])
            q = F.linear(x[:, :queries], q_weight, q_bias).view(batch, queries, self.heads, head_width) \
                .transpose(1, 2)
            k, v = F.linear(x, kv_weight, kv_bias).view(batch, slots, 2, self.heads, head_width) \
                .permute(2, 0, 3, 1, 4)
            x = x[:, :queries]
        attended = F.scaled_dot_product_attention(q, k, v, attn_mask=key_bias.to(q.dtype),
                                                  dropout_p=drop)
        attended = attended.transpose(1, 2).reshape(batch, x.shape[1], width)
        x = self.norm_attention(x + F.dropout(self.proj(attended), drop, self.training))
        hidden = F.dropout(F.relu(self.ff_in(x)), drop, self.training)
        return self.norm_ff(x + F.dropout(self.ff_out(hidden), drop, self.training))


def _key_bias(valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    bias = torch.zeros(valid.shape, dtype=dtype, device=valid.device)
    return bias.masked_fill(~valid, float("-inf"))[:, None, None, :]


class SpatialNet(nn.Module):
    """Per-point views -> one normalised output per target, and the token embedding."""

    def __init__(self, config: NetworkConfig, num_outputs: int = len(TARGETS)):
        super().__init__()
        self.config = config
        w = config.width
        self.register_buffer("feature_mean", torch.zeros(config.num_features))
        self.register_buffer("feature_std", torch.ones(config.num_features))
        self.view_mlp = nn.Sequential(nn.Linear(config.num_features, w), nn.ReLU(),
                                      nn.Linear(w, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU())
        layer = (w, config.heads, config.feedforward, config.dropout)
        self.views_encoder = EncoderLayer(*layer) if config.views_encoder else None
        self.token_encoder = EncoderLayer(*layer)
        self.token = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.count_embedding = nn.Linear(1, w) if config.view_count_input else None
        self.head = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, num_outputs))

    def embed(self, features: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """features (B, K, F) raw, valid (B, K) bool -> token embedding (B, W)."""
        if features.shape[1] > self.config.max_views:
            raise ValueError(f"{features.shape[1]} view slots, over the network's cap of "
                             f"{self.config.max_views}; subsample with view_slots")
        dtype = self.token.dtype
        x = ((features.float() - self.feature_mean) / self.feature_std).to(dtype)
        x = self.view_mlp(x) * valid[..., None].to(dtype)
        if self.views_encoder is not None:
            # A point no view sees attends to one zero slot here; the token ignores it below.
            keys = valid.clone()
            keys[:, 0] |= ~valid.any(dim=1)
            x = self.views_encoder(x, _key_bias(keys, dtype))
        token = self.token.expand(len(x), 1, -1)
        if self.count_embedding is not None:
            count = torch.log1p(valid.sum(dim=1, keepdim=True).to(dtype)) / np.log1p(self.config.max_views)
            token = token + self.count_embedding(count)[:, None, :]
        keys = torch.cat([torch.ones_like(valid[:, :1]), valid], dim=1)
        return self.token_encoder(torch.cat([token, x], dim=1), _key_bias(keys, dtype), queries=1)[:, 0]

    def forward(self, features: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(features, valid)).float()


def view_slots(indptr: np.ndarray | torch.Tensor, max_views: int):
    """Per point of a CSR chunk: (B, K) indices into its pair rows and the (B, K) valid mask,
    K = min(largest count, max_views), at least 1. Points with more views keep an evenly strided subset."""
    return view_slots_of(indptr[:-1], indptr[1:] - indptr[:-1], max_views)


def view_slots_of(starts: np.ndarray | torch.Tensor, counts: np.ndarray | torch.Tensor, max_views: int):
    """:func:`view_slots` for points whose pair rows are ``starts[i]`` ... ``starts[i] + counts[i]``
    (any subset of a CSR's points, in any order)."""
    lib = torch if isinstance(counts, torch.Tensor) else np
    kept = lib.minimum(counts, lib.full_like(counts, max_views))
    slots = max(1, int(kept.max()) if len(kept) else 1)  # one (masked) slot when none sees it
    j = lib.arange(slots)[None, :]
    if lib is torch:
        j = j.to(counts.device)
    valid = j < kept[:, None]
    source = starts[:, None] + (j * counts[:, None]) // lib.maximum(kept, lib.ones_like(kept))[:, None]
    return lib.where(valid, source, lib.zeros_like(source)), valid


def save_payload(path: Path, payload: dict) -> None:
    """Write a weights dict atomically, via a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as partial:
        torch.save(payload, partial)


def save_weights(path: Path, net: SpatialNet, scales: dict[str, TargetScale],
                 training: dict | None = None) -> None:
    """Write the weights file (see the module docstring)."""
    save_payload(path, spatial_payload(net, scales, training))


@dataclass
class LearnedModel:
    net: SpatialNet
    scales: dict[str, TargetScale]
    training: dict


def read_payload(path: Path, expected_format: str, device: str = "cpu") -> dict:
    """A weights file's dict, checked for format and feature version (LearnedModelError)."""
    path = Path(path)
    if not path.is_file():
        raise LearnedModelError(f"weights file {path} does not exist")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except OSError as error:  # unreadable (permissions, a folder, a failing disk)
        raise LearnedModelError(f"weights file {path} cannot be read: {error}") from None
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as error:
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise LearnedModelError(f"weights file {path} is truncated, not a torch file, or holds "
                                f"more than tensors and plain values ({type(error).__name__}: "
                                f"{first_line})") from None
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        raise LearnedModelError(f"{path} is not a {expected_format} weights file")
    if payload.get("feature_version") != FEATURE_VERSION:
        raise LearnedModelError(
            f"{path} was trained on feature version {payload.get('feature_version')}, but this "
            f"code computes version {FEATURE_VERSION}: retrain (recon train) or use matching code")
    return payload


def spatial_payload(net: SpatialNet, scales: dict[str, TargetScale], training: dict | None) -> dict:
    """The dict a spatial weights file holds (also nested in a learned_images file)."""
    return {
        "format": WEIGHTS_FORMAT, "format_version": WEIGHTS_FORMAT_VERSION,
        "feature_version": FEATURE_VERSION, "feature_names": list(FEATURE_NAMES),
        "network": dataclasses.asdict(net.config), "targets": list(TARGETS),
        "target_scales": {name: dataclasses.asdict(scale) for name, scale in scales.items()},
        "state_dict": {k: v.detach().float().cpu() for k, v in net.state_dict().items()},
        "training": training or {},
    }


def model_from_payload(payload: dict, path: Path, device: str = "cpu") -> LearnedModel:
    """The spatial model of a checked payload (read_payload)."""
    version = payload.get("format_version")
    if version not in READABLE_FORMAT_VERSIONS:
        raise LearnedModelError(f"{path} has weights format {version}; this code reads formats "
                                f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))}")
    try:
        legacy = {"min_views": 0, "views_encoder": True} if version == 2 else {}
        config = NetworkConfig(**{**legacy, **payload["network"]})
        scales = {name: TargetScale(**payload["target_scales"][name]) for name in TARGETS}
        check_network(config, scales, payload.get("feature_names"))
        net = SpatialNet(config)
        net.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as error:
        raise LearnedModelError(f"{path} does not hold a usable network: {error}") from None
    require_finite(net, path)
    return LearnedModel(net.to(device).eval(), scales, dict(payload.get("training", {})))


TARGET_TRANSFORMS = ("log", "identity", "logistic")


def check_network(config: NetworkConfig, scales: dict[str, TargetScale], feature_names) -> None:
    """ValueError for settings no network of this code can have, so that a hand-edited or
    foreign weights file is refused when it is loaded, not at its first prediction (or, with
    max_views 0, by answering every point as unseen)."""
    if config.num_features != NUM_FEATURES or list(feature_names or []) != list(FEATURE_NAMES):
        raise ValueError(f"features {feature_names} ({config.num_features}), but this code "
                         f"computes {list(FEATURE_NAMES)}")
    if min(config.width, config.heads, config.feedforward, config.max_views) < 1:
        raise ValueError("width, heads, feedforward and max_views must be >= 1")
    if not 0 <= config.min_views <= config.max_views:
        raise ValueError(f"min_views {config.min_views} is outside [0, max_views {config.max_views}]")
    if config.width % config.heads:
        raise ValueError(f"width {config.width} is not a multiple of heads {config.heads}")
    if not 0.0 <= config.dropout < 1.0:
        raise ValueError(f"dropout {config.dropout} is outside [0, 1)")
    for name, scale in scales.items():
        if scale.transform not in TARGET_TRANSFORMS:
            raise ValueError(f"target {name}: transform {scale.transform!r} is not one of "
                             f"{TARGET_TRANSFORMS}")
        if not (math.isfinite(scale.mean) and math.isfinite(scale.std) and scale.std > 0):
            raise ValueError(f"target {name}: mean {scale.mean} and std {scale.std} must be "
                             "finite, the std positive")


def require_finite(net: nn.Module, path) -> None:
    """LearnedModelError when a weight or buffer is NaN or inf (a diverged run): such a
    network answers NaN for every point."""
    bad = [name for name, value in [*net.named_parameters(), *net.named_buffers()]
           if value.is_floating_point() and not bool(torch.isfinite(value).all())]
    if bad:
        raise LearnedModelError(f"{path}: {len(bad)} tensors hold NaN or inf (first: {bad[0]}); "
                                "the run that wrote it diverged")


def load_weights(path: Path, device: str = "cpu") -> LearnedModel:
    """Read and check a weights file; LearnedModelError says what is wrong with it."""
    return model_from_payload(read_payload(path, WEIGHTS_FORMAT, device), Path(path), device)


def resolve_device(device: str) -> str:
    """'auto' -> the GPU when there is one, else the CPU; ValueError for a device that is not
    "cpu", "cuda" or "cuda:N", or a GPU this machine does not have (said as such, not later as
    an unreadable weights file)."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    kind, colon, index = device.partition(":")
    if device not in ("cpu", "cuda") and not (kind == "cuda" and colon and index.isdigit()):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if kind == "cuda" and (not torch.cuda.is_available()
                           or int(index or 0) >= torch.cuda.device_count()):
        raise ValueError(f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA "
                         "device(s); use auto or cpu")
    return device


FAST_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
"""CPU flags (/proc/cpuinfo) with native bf16 matrix instructions, which oneDNN uses: AMX
(Intel Sapphire Rapids and later) and AVX512-BF16 (Intel Cooper Lake, AMD Zen 4). Measured on
the 2-core AMD EPYC build machine (avx512_bf16, no AMX) on 2026-12-21: torch matmul 52 GFLOP/s
fp32, 263 bf16; the shipped network 1,669 -> 3,231 points/s at K = 30."""


def cpu_has_fast_bf16(cpuinfo: str) -> bool:
    """Whether a /proc/cpuinfo text lists one of :data:`FAST_BF16_CPU_FLAGS`."""
    flags = set()
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        if name.strip() == "flags":
            flags.update(value.split())
    return any(flag in flags for flag in FAST_BF16_CPU_FLAGS)


def bf16_is_fast(device: str) -> bool:
    """bf16 pays on a GPU and on CPUs with native bf16 instructions; elsewhere the CPU
    emulates it and fp32 is faster."""
    if device.startswith("cuda"):
        return True
    try:
        return cpu_has_fast_bf16(Path("/proc/cpuinfo").read_text())
    except OSError:
        return False


def resolve_precision(precision: str, device: str) -> str:
    """'auto' -> "bf16" where :func:`bf16_is_fast`, else "fp32"; others unchanged."""
    if precision == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    return precision


def predict_points(net: SpatialNet, points: np.ndarray, normals: np.ndarray, views: ViewSet,
                   visibility: Visibility, batch_size: int, device: str,
                   with_tokens: bool = False):
    """Normalised outputs (N, targets), ``batch_size`` points at a time: features exist only
    for one chunk's kept view slots, so memory is bounded whatever the request size.
    Chunks take the points in order of their view count, so a chunk pads to counts like its
    own (in request order a planner's chunks padded 1.6x the real slots, 2.5x the attention).
    ``with_tokens``: also the (N, width) token embeddings (the image branch's queries)."""
    outputs = np.zeros((visibility.num_points, len(TARGETS)), dtype=np.float32)
    tokens = np.zeros((visibility.num_points, net.config.width), dtype=np.float32) if with_tokens else None
    starts = visibility.indptr[:-1]
    counts = np.diff(visibility.indptr)
    by_count = np.argsort(counts, kind="stable")
    for start in range(0, visibility.num_points, batch_size):
        chunk = by_count[start:start + batch_size]
        index, valid = view_slots_of(starts[chunk], counts[chunk], net.config.max_views)
        rows = index[valid]
        pair_points = np.repeat(chunk, valid.sum(axis=1))
        features = np.zeros(index.shape + (net.config.num_features,), dtype=np.float32)
        features[valid] = point_view_features(points, normals, views, pair_points,
                                              visibility.view_index[rows])
        with torch.inference_mode():
            token = net.embed(torch.from_numpy(features).to(device), torch.from_numpy(valid).to(device))
            outputs[chunk] = net.head(token).float().cpu().numpy()
        if with_tokens:
            tokens[chunk] = token.float().cpu().numpy()
    return (outputs, tokens) if with_tokens else outputs


def cast_for_precision(net: SpatialNet, precision: str) -> SpatialNet:
    """fp32, or bf16 weights (faster than autocast on CPUs with AMX or AVX512-BF16; the normalisation
    buffers stay fp32)."""
    if precision == "fp32":
        return net.float()
    if precision == "bf16":
        mean, std = net.feature_mean.clone(), net.feature_std.clone()
        net = net.to(torch.bfloat16)
        net.feature_mean, net.feature_std = mean, std
        return net
    raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")


def spatial_flops_per_point(config: NetworkConfig, views: int) -> float:
    """Multiply-adds x 2 of one point with ``views`` views (for throughput in GFLOP/s)."""
    w, f, k = config.width, config.feedforward, views
    mlp = k * (config.num_features * w + 2 * w * w)
    views_encoder = k * (4 * w * w + 2 * w * f + 2 * k * w) if config.views_encoder else 0
    # Keys and values of every slot; the query, projection and feed-forward of the token alone.
    token_encoder = (k + 1) * 2 * w * w + 2 * w * w + 2 * w * f + 2 * (k + 1) * w
    return 2.0 * (mlp + views_encoder + token_encoder + w * w + w * len(TARGETS))
