"""The learned predictor's image branch (paper section 4.2): what the pre-flight images say
about a proxy point, added to what the spatial network says from the planned views alone.

1. ``ImageFeatureNet``: a small feature pyramid (three stride-2 stages, the 1/8 stage merged
   into the 1/4 one) giving a 32-channel map at a quarter of the image resolution, unit length
   per pixel. The paper uses Cascade-MVS's pretrained feature network; no pretrained weights
   can be fetched here, so it is pretrained on the simulator's exact pixel correspondences
   (learning/train_images.py) and then frozen.
2. ``preflight_tokens``: each pre-flight image that sees a point (ray cast on the proxy with
   the images' recorded poses, as the flight's views are) gives the point one token: the map
   bilinearly sampled at the point's projection (32 numbers); its cosine to the mean of the
   point's samples (photo-consistency: a proxy point off the true surface projects onto
   different things in different images); its distinctiveness, one minus the mean cosine to
   the map two cells away in four directions (a textureless patch, which photogrammetry
   cannot match, looks the same all around); and the six point-view features of that
   image's pose (prediction.features). At most ``max_views`` images per point, strided as
   learned.view_slots does. ``ImageBranchConfig.token_columns`` chooses which of them enter
   the branch.
3. ``ImageBranch``: an MLP lifts each token to the width, a learnable "no image" token joins
   them (a point no pre-flight image sees attends to it alone), a transformer decoder layer
   whose query is the spatial network's token cross-attends to them, and a head gives a
   correction to the spatial network's completeness logit. The head's last layer starts at
   zero, so training starts from the spatial prediction (a deviation from the paper, whose
   head predicts from the decoder alone: README, learned predictor).

Pixel coordinates follow CameraModel.project (pixel centres at +0.5); a map of a W-pixel-wide
image is sampled with ``grid_sample(align_corners=False)`` at x = 2 u / W - 1, which puts the
map's outer cell edges on the image's edges (exactly so when W and H are multiples of 4;
the convolutions' own sub-cell offset is the same in training and in use).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from recon_core.geometry.camera import ViewSet
from recon_core.geometry.visibility import Visibility
from recon_core.prediction.features import FEATURE_VERSION, NUM_FEATURES, point_view_features
from recon_core.prediction.learned import (
    WEIGHTS_FORMAT,
    LearnedModel,
    LearnedModelError,
    model_from_payload,
    read_payload,
    require_finite,
    save_payload,
    view_slots,
)

IMAGE_FEATURE_CHANNELS = 32
"""Channels of a pre-flight image's feature map (the paper's Cascade-MVS maps have 32)."""
FEATURE_STRIDE = 4
"""Image pixels per feature-map cell."""
TOKEN_DIM = IMAGE_FEATURE_CHANNELS + 2 + NUM_FEATURES
"""Per (point, pre-flight image): sampled feature, photo-consistency, distinctiveness, pose."""
TOKEN_COLUMNS = {"all": slice(0, TOKEN_DIM), "invariant": slice(IMAGE_FEATURE_CHANNELS, TOKEN_DIM)}
"""Token columns the branch may take: everything, or what does not depend on what the
surface looks like (photo-consistency, distinctiveness, pose)."""
DISTINCTIVENESS_CELLS = 2.0
"""How far (feature-map cells) distinctiveness compares a sample with its surroundings."""


def _stage(inputs: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(inputs, outputs, 3, 2, 1), nn.ReLU(inplace=True),
                         nn.Conv2d(outputs, outputs, 3, 1, 1), nn.ReLU(inplace=True))


class ImageFeatureNet(nn.Module):
    """RGB image (B, 3, H, W) in [0, 1] -> unit feature map (B, 32, H/4, W/4)."""

    def __init__(self, channels: int = IMAGE_FEATURE_CHANNELS):
        super().__init__()
        self.stage1, self.stage2, self.stage3 = _stage(3, 16), _stage(16, 32), _stage(32, 64)
        self.lateral2, self.lateral3 = nn.Conv2d(32, channels, 1), nn.Conv2d(64, channels, 1)
        self.out = nn.Conv2d(channels, channels, 3, 1, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        # Per-image standardisation: exposure changes between images (the renderer's
        # degradation, a real camera's auto-exposure) do not move the features.
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        std = images.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-3)
        quarter = self.stage2(self.stage1((images - mean) / std))
        eighth = self.stage3(quarter)
        merged = self.lateral2(quarter) + F.interpolate(self.lateral3(eighth), size=quarter.shape[-2:],
                                                        mode="bilinear", align_corners=False)
        return F.normalize(self.out(F.relu(merged)), dim=1)


def image_tensor(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0


def feature_maps(net: ImageFeatureNet, images: list[np.ndarray], batch: int = 4) -> torch.Tensor:
    """Feature maps (N, C, H/4, W/4) of N same-size RGB uint8 images, in inference mode, run on
    the network's device and kept on the CPU (where the pixel lookups run)."""
    net.eval()
    device = next(net.parameters()).device
    maps = []
    with torch.inference_mode():
        for start in range(0, len(images), batch):
            chunk = torch.stack([image_tensor(image) for image in images[start:start + batch]])
            maps.append(net(chunk.to(device)).cpu())
    return torch.cat(maps) if maps else torch.zeros(0, IMAGE_FEATURE_CHANNELS, 0, 0)


def feature_map_bytes(count: int, width: int, height: int) -> int:
    """Memory (bytes, float32) of ``count`` feature maps of ``width`` x ``height`` images."""
    return count * IMAGE_FEATURE_CHANNELS * -(-height // FEATURE_STRIDE) * -(-width // FEATURE_STRIDE) * 4


def sample_maps(maps: torch.Tensor, image_index: np.ndarray, uv: np.ndarray, width: int,
                height: int) -> torch.Tensor:
    """(P, C) features of maps[image_index[k]] at pixel uv[k] (bilinear, border-clamped)."""
    out = torch.zeros(len(image_index), maps.shape[1], dtype=maps.dtype)
    image_index = np.asarray(image_index)
    for image in np.unique(image_index):
        rows = np.nonzero(image_index == image)[0]
        grid = torch.from_numpy(np.stack([2.0 * uv[rows, 0] / width - 1.0,
                                          2.0 * uv[rows, 1] / height - 1.0], axis=1)).to(maps.dtype)
        sampled = F.grid_sample(maps[int(image)][None], grid[None, None], mode="bilinear",
                                padding_mode="border", align_corners=False)
        out[torch.from_numpy(rows)] = sampled[0, :, 0].T
    return out


def sample_maps_differentiable(maps: torch.Tensor, uv: torch.Tensor, width: int,
                               height: int) -> torch.Tensor:
    """(B, N, C) features of each of B maps at its own N pixels uv (B, N, 2), with gradients."""
    grid = torch.stack([2.0 * uv[..., 0] / width - 1.0, 2.0 * uv[..., 1] / height - 1.0], dim=-1)
    sampled = F.grid_sample(maps, grid[:, None].to(maps.dtype), mode="bilinear",
                            padding_mode="border", align_corners=False)
    return sampled[:, :, 0].permute(0, 2, 1)


@dataclass
class PreflightTokens:
    """CSR over points: point i's tokens are rows indptr[i]:indptr[i+1] of ``tokens``."""

    indptr: np.ndarray
    tokens: np.ndarray
    """(pairs, TOKEN_DIM) float32 (see the module docstring)."""

    def slots(self, points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded (B, K, TOKEN_DIM) tokens of the given points and their (B, K) valid mask."""
        counts = self.indptr[points + 1] - self.indptr[points]
        slots = max(1, int(counts.max()) if len(counts) else 1)
        j = np.arange(slots)[None, :]
        valid = j < counts[:, None]
        rows = np.where(valid, self.indptr[points][:, None] + j, 0)
        tokens = np.zeros((len(points), slots, TOKEN_DIM), dtype=np.float32)
        tokens[valid] = self.tokens[rows[valid]]
        return torch.from_numpy(tokens), torch.from_numpy(valid)


def preflight_tokens(maps: torch.Tensor, views: ViewSet, points: np.ndarray, normals: np.ndarray,
                     visibility: Visibility, max_views: int) -> PreflightTokens:
    """Tokens of every (point, pre-flight image that sees it); ``visibility`` is the points'
    visibility in ``views`` (the pre-flight poses), ``maps`` their images' feature maps."""
    if len(maps) != len(views):
        raise ValueError(f"{len(maps)} feature maps for {len(views)} pre-flight views")
    index, valid = view_slots(visibility.indptr, max_views)
    counts = valid.sum(axis=1)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    pair_points = np.repeat(np.arange(visibility.num_points), counts)
    pair_views = visibility.view_index[index[valid]].astype(np.int64)
    if len(pair_points) == 0:
        return PreflightTokens(indptr, np.zeros((0, TOKEN_DIM), np.float32))
    offset = np.asarray(points, dtype=np.float64)[pair_points] - views.positions[pair_views]
    in_camera = np.einsum("pji,pj->pi", views.rotations[pair_views], offset)  # R^T (x - v)
    uv, _ = views.camera.project(in_camera)
    width, height = views.camera.width, views.camera.height
    sampled = sample_maps(maps.float(), pair_views, uv, width, height).numpy()
    step = DISTINCTIVENESS_CELLS * FEATURE_STRIDE
    around = [sample_maps(maps.float(), pair_views, uv + offset, width, height).numpy()
              for offset in ((step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step))]
    distinctiveness = 1.0 - np.mean([np.einsum("pc,pc->p", sampled, a) for a in around], axis=0)
    sums = np.add.reduceat(sampled, indptr[:-1][counts > 0], axis=0)
    mean = np.zeros((visibility.num_points, sampled.shape[1]), np.float32)
    mean[counts > 0] = sums / counts[counts > 0, None]
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-9)
    consistency = np.einsum("pc,pc->p", sampled, mean[pair_points])
    geometry = point_view_features(points, normals, views, pair_points, pair_views)
    tokens = np.concatenate([sampled, consistency[:, None], distinctiveness[:, None], geometry],
                            axis=1).astype(np.float32)
    return PreflightTokens(indptr, tokens)


def seen_tokens(maps: torch.Tensor, views: ViewSet, points: np.ndarray, normals: np.ndarray,
                caster, max_range: float, max_views: int) -> PreflightTokens:
    """preflight_tokens of the points, with their visibility in the pre-flight ``views`` ray
    cast on the proxy held by ``caster`` (what a deployed predictor knows)."""
    from recon_core.geometry.visibility import VisibilityConfig, compute_visibility

    visibility = compute_visibility(points, normals, views, caster, VisibilityConfig(max_range=max_range))
    return preflight_tokens(maps, views, points, normals, visibility, max_views)


@dataclass
class ImageBranchConfig:
    """Sizes of the image branch (module docstring)."""

    width: int = 128
    """Width of the token MLP and the decoder (the shipped spatial network's width)."""
    spatial_width: int = 128
    """Width of the spatial network's token it takes as its query."""
    heads: int = 2
    """Attention heads of the decoder."""
    feedforward: int = 256
    """Hidden width of the decoder's feed-forward block."""
    dropout: float = 0.1
    """Dropout in the decoder (training only)."""
    max_views: int = 16
    """Most pre-flight images per point (more are strided, as learned.view_slots does)."""
    token_columns: str = "invariant"
    """Which token columns enter the branch (TOKEN_COLUMNS): "invariant" (no raw appearance
    features: on the default dataset's validation scene the branch with them gained 0.003
    Spearman over the spatial network, without them 0.007; five training scenes let it
    memorise appearance), or "all"."""


class ImageBranch(nn.Module):
    """(spatial token, pre-flight tokens) -> correction of the completeness logit."""

    def __init__(self, config: ImageBranchConfig):
        super().__init__()
        self.config = config
        w = config.width
        if config.token_columns not in TOKEN_COLUMNS:
            raise ValueError(f"token_columns must be one of {sorted(TOKEN_COLUMNS)}, "
                             f"not {config.token_columns!r}")
        self.columns = TOKEN_COLUMNS[config.token_columns]
        self.register_buffer("token_mean", torch.zeros(TOKEN_DIM))
        self.register_buffer("token_std", torch.ones(TOKEN_DIM))
        inputs = len(range(TOKEN_DIM)[self.columns])
        self.token_mlp = nn.Sequential(nn.Linear(inputs, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU())
        self.query = nn.Linear(config.spatial_width, w)
        self.no_image = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.attention = nn.MultiheadAttention(w, config.heads, dropout=config.dropout,
                                               batch_first=True)
        self.norm_attention, self.norm_ff = nn.LayerNorm(w), nn.LayerNorm(w)
        self.ff = nn.Sequential(nn.Linear(w, config.feedforward), nn.ReLU(),
                                nn.Dropout(config.dropout), nn.Linear(config.feedforward, w))
        self.head = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, 1))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, spatial_token: torch.Tensor, tokens: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """spatial_token (B, Ws), tokens (B, K, TOKEN_DIM), valid (B, K) -> (B,) logit change."""
        normalised = (tokens.float() - self.token_mean) / self.token_std
        keys = self.token_mlp(normalised[..., self.columns])
        keys = torch.cat([self.no_image.expand(len(keys), 1, -1), keys], dim=1)
        ignored = torch.cat([torch.zeros_like(valid[:, :1]), ~valid], dim=1)
        query = self.query(spatial_token.float())[:, None]
        attended, _ = self.attention(query, keys, keys, key_padding_mask=ignored, need_weights=False)
        x = self.norm_attention(query + attended)
        x = self.norm_ff(x + self.ff(x))
        return self.head(x[:, 0])[:, 0]


def require_logistic_completeness(spatial: LearnedModel, path) -> None:
    """The branch corrects the spatial network's completeness *logit*: a network trained with
    another completeness loss (TrainConfig.completeness_loss "l1") has no logit to correct."""
    transform = spatial.scales["completeness"].transform
    if transform != "logistic":
        raise LearnedModelError(f"{path}: the spatial network's completeness output is "
                                f"{transform!r}, not a logit; the image branch needs one trained "
                                "with completeness_loss bce")


IMAGE_WEIGHTS_FORMAT = "recon_core.learned_images"
IMAGE_WEIGHTS_FORMAT_VERSION = 1


def save_image_weights(path, spatial_weights, features: ImageFeatureNet, branch: ImageBranch,
                       training: dict) -> None:
    """One file with all three parts: the spatial network's payload (copied from
    ``spatial_weights``), the feature network and the branch; torch.load(weights_only=True)."""
    save_payload(path, {
        "format": IMAGE_WEIGHTS_FORMAT, "format_version": IMAGE_WEIGHTS_FORMAT_VERSION,
        "feature_version": FEATURE_VERSION, "spatial": read_payload(spatial_weights, WEIGHTS_FORMAT),
        "image_features": {"channels": IMAGE_FEATURE_CHANNELS,
                           "state_dict": {k: v.detach().float().cpu()
                                          for k, v in features.state_dict().items()}},
        "image_branch": {"config": dataclasses.asdict(branch.config),
                         "state_dict": {k: v.detach().float().cpu()
                                        for k, v in branch.state_dict().items()}},
        "training": training})


@dataclass
class LearnedImagesModel:
    spatial: LearnedModel
    features: ImageFeatureNet
    branch: ImageBranch
    training: dict

    @property
    def preflight_max_range(self) -> float:
        """Range within which a pre-flight image counted as seeing a point in training."""
        return float(self.training.get("preflight_max_range", 250.0))


def load_image_weights(path, device: str = "cpu") -> LearnedImagesModel:
    """Read and check a learned_images weights file (LearnedModelError says what is wrong)."""
    payload = read_payload(path, IMAGE_WEIGHTS_FORMAT, device)
    if payload.get("format_version") != IMAGE_WEIGHTS_FORMAT_VERSION:
        raise LearnedModelError(f"{path} has weights format {payload.get('format_version')}; this "
                                f"code reads format {IMAGE_WEIGHTS_FORMAT_VERSION}")
    try:
        spatial = model_from_payload(payload["spatial"], path, device)
        require_logistic_completeness(spatial, path)
        if payload["image_features"]["channels"] != IMAGE_FEATURE_CHANNELS:
            raise LearnedModelError(f"{path}: feature maps of {payload['image_features']['channels']} "
                                    f"channels; this code makes {IMAGE_FEATURE_CHANNELS}")
        features = ImageFeatureNet()
        features.load_state_dict(payload["image_features"]["state_dict"])
        branch = ImageBranch(ImageBranchConfig(**payload["image_branch"]["config"]))
        branch.load_state_dict(payload["image_branch"]["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as error:
        raise LearnedModelError(f"{path} does not hold a usable image branch: {error}") from None
    require_finite(features, path)
    require_finite(branch, path)
    return LearnedImagesModel(spatial, features.to(device).eval(), branch.to(device).eval(),
                              dict(payload.get("training", {})))


@dataclass
class PreflightImages:
    """Pre-flight images with the poses the flight log recorded for them."""

    views: ViewSet
    images: list[np.ndarray]
    """RGB uint8 (H, W, 3), the size of views.camera."""

    def __post_init__(self):
        if len(self.images) != len(self.views):
            raise ValueError(f"{len(self.images)} pre-flight images for {len(self.views)} poses")
        size = (self.views.camera.height, self.views.camera.width, 3)
        wrong = [k for k, image in enumerate(self.images) if image.shape != size]
        if wrong:
            raise ValueError(f"pre-flight images {wrong[:5]} are not {size[1]} x {size[0]} RGB")


def read_rgb(path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3); ValueError naming the file when it cannot be read."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"image {path} is missing or unreadable")
    return np.ascontiguousarray(image[..., ::-1])


def load_preflight_dir(directory) -> PreflightImages:
    """A pre-flight folder as the simulation lab writes one: ``recorded.json`` (the flight log's
    poses; ``views.json`` when there is no log) and ``images/00000.png``, one per pose."""
    from pathlib import Path

    from recon_core.geometry.views_io import load_views

    directory = Path(directory)
    poses = next((directory / name for name in ("recorded.json", "views.json")
                  if (directory / name).is_file()), None)
    if poses is None:
        raise ValueError(f"{directory} has neither recorded.json nor views.json")
    try:
        views = load_views(poses)
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{poses} is not a views file: {error!r}") from None
    images = [read_rgb(directory / "images" / f"{k:05d}.png") for k in range(len(views))]
    return PreflightImages(views, images)


def branch_logits(branch: ImageBranch, spatial_logits: np.ndarray, spatial_tokens: np.ndarray,
                  tokens: PreflightTokens, batch_size: int, device: str) -> np.ndarray:
    """Completeness logits with the pre-flight images: the spatial logit plus the branch's
    correction, ``batch_size`` points at a time."""
    out = np.asarray(spatial_logits, np.float32).copy()
    with torch.inference_mode():
        for start in range(0, len(out), batch_size):
            points = np.arange(start, min(start + batch_size, len(out)))
            image_tokens, valid = tokens.slots(points)
            delta = branch(torch.from_numpy(spatial_tokens[points]).to(device),
                           image_tokens.to(device), valid.to(device))
            out[points] += delta.float().cpu().numpy()
    return out


def predict_with_images(model: LearnedImagesModel, points: np.ndarray, normals: np.ndarray,
                        views: ViewSet, visibility: Visibility, preflight_views: ViewSet,
                        preflight_maps: torch.Tensor, caster, batch_size: int,
                        device: str, cache: TokenCache | None = None) -> np.ndarray:
    """Completeness in [0, 1] of each point for the planned ``views`` (``visibility``), with
    the pre-flight images (their recorded poses and feature maps) seen through ``caster``'s
    proxy. ``cache``: keeps the points' pre-flight tokens for the next call."""
    from recon_core.prediction.learned import answered_points, predict_points

    completeness = np.zeros(len(points))  # the floor of points with too few views
    answered = answered_points(visibility, model.spatial.net.config.min_views)
    if not len(answered):
        return completeness
    if len(answered) < len(points):
        points, normals, visibility = points[answered], normals[answered], visibility.rows(answered)
    outputs, spatial_tokens = predict_points(model.spatial.net, points, normals, views, visibility,
                                             batch_size, device, with_tokens=True)
    tokens = (cache or TokenCache()).tokens(model, points, normals, preflight_views, preflight_maps,
                                            caster)
    logits = branch_logits(model.branch, outputs[:, 1], spatial_tokens, tokens, batch_size, device)
    completeness[answered] = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    return completeness


class TokenCache:
    """Pre-flight tokens of the points already asked about, by their exact coordinates and
    normal: a planner's incremental evaluator asks about the same sample points again and
    again, and their pre-flight tokens (a ray cast per image) do not change while the proxy
    and the pre-flight images stay. Holds at most ``max_rows`` token rows (about 160 B each;
    then it starts over)."""

    CHUNK_POINTS = 4096
    """Points whose tokens are made at a time: bounds the memory of a large request (each
    point's pixel lookups at up to max_views images, five samples each)."""

    def __init__(self, max_rows: int = 2_000_000):
        self.max_rows = max_rows
        self._rows: dict[bytes, np.ndarray] = {}
        self._held = 0

    def tokens(self, model: LearnedImagesModel, points: np.ndarray, normals: np.ndarray,
               preflight_views: ViewSet, preflight_maps: torch.Tensor, caster) -> PreflightTokens:
        keys = [p.tobytes() + n.tobytes() for p, n in zip(points, normals)]
        missing = [k for k, key in enumerate(keys) if key not in self._rows]
        for start in range(0, len(missing), self.CHUNK_POINTS):
            part = missing[start:start + self.CHUNK_POINTS]
            chosen = np.asarray(part)
            new = seen_tokens(preflight_maps, preflight_views, points[chosen], normals[chosen], caster,
                              model.preflight_max_range, model.branch.config.max_views)
            fresh = {keys[k]: new.tokens[new.indptr[local]:new.indptr[local + 1]]
                     for local, k in enumerate(part)}
            if self._held + len(new.tokens) > self.max_rows:  # full: keep only what is asked now
                self._rows = {key: self._rows[key] for key in keys if key in self._rows}
                self._held = sum(len(r) for r in self._rows.values())
            self._rows.update(fresh)
            self._held += len(new.tokens)
        rows = [self._rows[key] for key in keys]
        indptr = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
        stacked = np.concatenate(rows) if indptr[-1] else np.zeros((0, TOKEN_DIM), np.float32)
        return PreflightTokens(indptr, stacked)


class PreflightWatcher:
    """A pre-flight folder that may appear or be rewritten while a node runs (proxy_builder's
    stream build rewrites its work_dir/preflight before it publishes each proxy): ``poll()``
    gives the images when the folder is new or was rewritten since the last poll, else None."""

    def __init__(self, directory):
        from pathlib import Path

        self.directory = Path(directory)
        self._stamp = None

    def _poses_stamp(self):
        for name in ("recorded.json", "views.json"):
            try:
                stat = (self.directory / name).stat()
            except OSError:
                continue
            return name, stat.st_ino, stat.st_mtime_ns
        return None

    def poll(self) -> PreflightImages | None:
        """New images, None when unchanged or not there (ValueError: there but unreadable)."""
        stamp = self._poses_stamp()
        if stamp is None or stamp == self._stamp:
            return None
        images = load_preflight_dir(self.directory)
        self._stamp = stamp
        return images
