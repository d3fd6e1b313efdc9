"""Training the image branch (prediction.image_branch) on a simulation-lab dataset.

Stage 1, the feature network: the simulator rendered every pre-flight image with a depth map
at its true pose, which gives exact pixel correspondences between overlapping images for free.
The network is pretrained on them with a symmetric InfoNCE loss: a pixel's feature must pick
its correspondence out of the features at the other sampled correspondences of the same image
pair. Only training scenes (not the validation scene, never the test split) are read; the
validation score is the top-1 matching accuracy on the validation scene's image pairs, next to
the untrained network's.

Stage 2, the branch: the shipped spatial network is frozen; for each sample file its token and
completeness logit are computed once per point (at most ``max_points_per_file`` labelled
points), the pre-flight tokens once per (scene, proxy level), and the branch learns a
correction of the logit by binary cross entropy on the completeness target, all four proxy
levels. The epoch of best validation Spearman is kept.

The weights file (``learned_images.pt``) nests the spatial network's payload, so one file
serves ``learned_images``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from tqdm import tqdm

from recon_core.atomic_files import atomic_path
from recon_core.geometry.views_io import load_views
from recon_core.geometry.visibility import Visibility
from recon_core.learning.tables import manifest_hash, read_manifest, read_sample_file
from recon_core.machine import describe_machine
from recon_core.metrics import spearman
from recon_core.prediction import image_branch as ib
from recon_core.prediction.learned import floored_logits, load_weights, resolve_device, save_payload
from recon_core.prediction.models import SHIPPED_WEIGHTS

WEIGHTS = "learned_images.pt"
MODEL_CARD = "learned_images.md"
CHECKPOINT = "image_checkpoint.pt"
"""Stage 2's state after its last epoch, to resume from."""
LOG_CSV = "image_log.csv"
CURVES_PNG = "image_curves.png"


@dataclass
class ImageTrainConfig:
    """One image-branch run; ``{"preset": "images_default", ...}`` selects it in recon train."""

    dataset: str = "out/sim_default"
    """Dataset directory of `recon sim generate` (with pre-flight images)."""
    out: str = "out/train_images"
    """Run directory: feature network, token caches, log, weights, model card."""
    spatial_weights: str = ""
    """The frozen spatial network; empty = the shipped learned.pt."""
    feature_weights: str = ""
    """A feature network pretrained by an earlier run (its image_features.pt) to reuse;
    empty = pretrain one into ``out`` (or reuse the one already there)."""
    cache_dir: str = ""
    """Where stage 2's point tables are cached (keyed by everything they depend on); empty
    = ``out``/cache. Runs that differ only in the branch can share one."""
    branch: ib.ImageBranchConfig = field(default_factory=ib.ImageBranchConfig)
    """Sizes of the branch."""
    validation_scenes: tuple[str, ...] = ()
    """Held-out training scenes; empty = the spatial network's own validation scenes where
    this dataset has them among its training scenes, else train.split_entries' default."""
    pretrain_steps: int = 600
    """Optimiser steps of the feature network (stage 1)."""
    pretrain_pairs: int = 2
    """Image pairs per stage-1 step."""
    pretrain_pixels: int = 384
    """Correspondences per image pair (each one's negatives are the others)."""
    pretrain_temperature: float = 0.07
    """InfoNCE temperature."""
    pretrain_learning_rate: float = 1e-3
    """AdamW learning rate of stage 1."""
    preflight_max_range: float = 250.0
    """Farthest pre-flight image that counts as seeing a point (metres; oblique pre-flights at
    90 m see the far edge of their footprint at about 200 m)."""
    epochs: int = 6
    """Epochs of stage 2 (validation peaked in the first two on the default dataset)."""
    max_points_per_file: int = 4000
    """Labelled points drawn per sample file for stage 2 (0 = all)."""
    batch_size: int = 256
    """Points per stage-2 step."""
    learning_rate: float = 5e-4
    """AdamW learning rate of stage 2."""
    weight_decay: float = 1e-4
    """AdamW weight decay of both stages."""
    monotone_weight: float = 0.0
    """Weight of the penalty on a prediction that rises when half a point's views are taken
    away (learning.config.TrainConfig.monotone_weight): each point's table row also holds the
    frozen spatial network's token and logit from a random half of its views; 0 = off. The
    log's val_rises_with_fewer_views (the share of validation points whose logit rises by
    over 0.05) and val_mean_rise_with_fewer_views (the mean of max(0, rise), what the penalty
    lowers) are measured either way."""
    threads: int = 0
    """torch CPU threads; 0 = torch's default."""
    device: str = "auto"
    """torch device; "auto" = the GPU when there is one."""
    seed: int = 0
    """Seed of sampling, shuffling and initialisation."""


def preflight_dir(dataset: Path, scene: str) -> Path:
    return Path(dataset) / "flights" / scene / "preflight"


# --- stage 1: correspondences -------------------------------------------------------------


@dataclass
class PreflightScene:
    """One scene's pre-flight images, depth maps and true poses (for correspondences)."""

    images: list[np.ndarray]
    depths: list[np.ndarray]
    views: object
    pairs: list[tuple[int, int]]


def load_preflight_scene(dataset: Path, scene: str, min_overlap: float = 0.3) -> PreflightScene:
    """A dataset scene's pre-flight images, depths and true poses (views.json)."""
    directory = preflight_dir(dataset, scene)
    views = load_views(directory / "views.json")  # true poses: the images were rendered there
    images = [ib.read_rgb(directory / "images" / f"{k:05d}.png") for k in range(len(views))]
    depths = []
    for k in range(len(views)):
        with np.load(directory / "depth" / f"{k:05d}.npz") as data:
            depths.append(data["depth"].astype(np.float32))
    return preflight_scene(images, depths, views, min_overlap)


def preflight_scene(images, depths, views, min_overlap: float = 0.3) -> PreflightScene:
    """Images, z-depth maps (inf where nothing was hit) and true poses -> the image pairs that
    overlap by at least ``min_overlap``."""
    rng = np.random.default_rng(0)
    probes = 256  # a pair overlaps by the fraction of 256 random pixels of i that j sees
    pairs = [(i, j) for i in range(len(views)) for j in range(len(views)) if i != j and len(
        correspondences(views, depths, i, j, probes, rng, candidates=probes)[0]) >= probes * min_overlap]
    return PreflightScene(list(images), list(depths), views, pairs)


def correspondences(views, depths, i: int, j: int, count: int, rng: np.random.Generator,
                    candidates: int = 0):
    """Up to ``count`` pixel pairs (uv in image i, uv in image j) of one true surface point,
    from ``candidates`` random pixels of i (default 8 x count): back-projected with i's depth,
    projected into j, kept where j's depth agrees (not occluded)."""
    camera = views.camera
    depth_i, depth_j = depths[i], depths[j]
    candidates = candidates or 8 * count
    cols, rows = rng.integers(0, camera.width, candidates), rng.integers(0, camera.height, candidates)
    u, v, z = cols + 0.5, rows + 0.5, depth_i[rows, cols]  # pixel centres: the depth's own rays
    ok = np.isfinite(z)
    u, v, z = u[ok], v[ok], z[ok]
    in_i = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    world = in_i @ views.rotations[i].T + views.positions[i]
    in_j = (world - views.positions[j]) @ views.rotations[j]
    uv_j, inside = camera.project(in_j)
    inside &= (uv_j[:, 0] < camera.width) & (uv_j[:, 1] < camera.height)
    seen = np.zeros(len(u), bool)
    cols = np.clip(uv_j[inside, 0].astype(int), 0, camera.width - 1)
    rows = np.clip(uv_j[inside, 1].astype(int), 0, camera.height - 1)
    depth_there = depth_j[rows, cols]
    seen[np.nonzero(inside)[0]] = np.abs(depth_there - in_j[inside, 2]) < 0.01 * in_j[inside, 2] + 0.1
    keep = np.nonzero(seen)[0][:count]
    return np.stack([u[keep], v[keep]], axis=1), uv_j[keep]


def _pair_batch(scene: PreflightScene, pairs, pixels: int, rng: np.random.Generator):
    images, uv_a, uv_b = [], [], []
    for i, j in pairs:
        a, b = correspondences(scene.views, scene.depths, i, j, pixels, rng)
        if len(a) < pixels:
            return None
        images += [ib.image_tensor(scene.images[i]), ib.image_tensor(scene.images[j])]
        uv_a.append(a)
        uv_b.append(b)
    return torch.stack(images), torch.from_numpy(np.stack(uv_a)), torch.from_numpy(np.stack(uv_b))


def _matching(net: ib.ImageFeatureNet, batch, camera, temperature: float):
    """(InfoNCE loss, top-1 matching accuracy) of one batch of image pairs."""
    images, uv_a, uv_b = batch
    maps = net(images)
    a = ib.sample_maps_differentiable(maps[0::2], uv_a, camera.width, camera.height)
    b = ib.sample_maps_differentiable(maps[1::2], uv_b, camera.width, camera.height)
    a, b = F.normalize(a, dim=-1), F.normalize(b, dim=-1)
    logits = torch.einsum("pnc,pmc->pnm", a, b) / temperature
    labels = torch.arange(logits.shape[1]).expand(logits.shape[0], -1)
    loss = 0.5 * (F.cross_entropy(logits.flatten(0, 1), labels.flatten())
                  + F.cross_entropy(logits.transpose(1, 2).flatten(0, 1), labels.flatten()))
    accuracy = (logits.argmax(-1) == labels).float().mean()
    return loss, float(accuracy)


def matching_accuracy(net: ib.ImageFeatureNet, scene: PreflightScene, pairs: int, pixels: int,
                      seed: int = 7) -> float:
    """Mean top-1 matching accuracy over fixed pairs of a scene (stage 1's validation)."""
    rng = np.random.default_rng(seed)
    chosen = [scene.pairs[k] for k in rng.choice(len(scene.pairs), min(pairs, len(scene.pairs)),
                                                 replace=False)]
    net.eval()
    scores = []
    with torch.inference_mode():
        for pair in chosen:
            batch = _pair_batch(scene, [pair], pixels, rng)
            if batch is not None:
                scores.append(_matching(net, batch, scene.views.camera, 0.07)[1])
    return float(np.mean(scores)) if scores else float("nan")


def fit_features(net: ib.ImageFeatureNet, scenes: list[PreflightScene],
                 config: ImageTrainConfig) -> list[tuple[float, float]]:
    """``config.pretrain_steps`` InfoNCE steps on random overlapping pairs of the scenes;
    (loss, top-1 accuracy) per step."""
    optimizer = torch.optim.AdamW(net.parameters(), lr=config.pretrain_learning_rate,
                                  weight_decay=config.weight_decay)
    rng = np.random.default_rng([config.seed, 1])
    history = []
    net.train()
    for step in tqdm(range(config.pretrain_steps), desc="feature network", leave=False):
        scene = scenes[int(rng.integers(len(scenes)))]
        pairs = [scene.pairs[k] for k in rng.choice(len(scene.pairs), config.pretrain_pairs)]
        batch = _pair_batch(scene, pairs, config.pretrain_pixels, rng)
        if batch is None:
            continue
        for group in optimizer.param_groups:  # cosine decay after a short warm-up
            group["lr"] = config.pretrain_learning_rate * min(1.0, (step + 1) / 50) * 0.5 * (
                1 + np.cos(np.pi * step / config.pretrain_steps))
        loss, accuracy = _matching(net, batch, scene.views.camera, config.pretrain_temperature)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        history.append((float(loss.detach()), accuracy))
    return history


def pretrain_features(config: ImageTrainConfig, train_scenes: list[str], validation_scene: str,
                      out: Path) -> tuple[ib.ImageFeatureNet, dict]:
    """Stage 1 (module docstring); reuses config.feature_weights, or ``out``/image_features.pt
    when it exists."""
    path = Path(config.feature_weights) if config.feature_weights else out / "image_features.pt"
    if config.feature_weights and not path.is_file():
        raise ValueError(f"feature_weights {path} does not exist")
    torch.manual_seed(config.seed)
    net = ib.ImageFeatureNet()
    key = _pretraining_key(config, train_scenes, validation_scene)
    if path.is_file():
        stored = torch.load(path, weights_only=True)
        if not config.feature_weights and stored["record"].get("key") != key:
            raise ValueError(f"{path} was pretrained on other pre-flight images or settings; "
                             "delete it to pretrain again, or name it as feature_weights to reuse it")
        net.load_state_dict(stored["state_dict"])
        return net, stored["record"]
    validation = load_preflight_scene(Path(config.dataset), validation_scene)
    untrained = matching_accuracy(net, validation, 24, config.pretrain_pixels)
    scenes = [load_preflight_scene(Path(config.dataset), name) for name in tqdm(
        train_scenes, desc="pre-flight images", leave=False)]
    started = time.perf_counter()
    history = fit_features(net, scenes, config)
    trained = matching_accuracy(net, validation, 24, config.pretrain_pixels)
    record = {"steps": config.pretrain_steps, "seconds": time.perf_counter() - started,
              "scenes": train_scenes, "validation_scene": validation_scene,
              "final_train_loss": float(np.mean([h[0] for h in history[-50:]])) if history else None,
              "validation_top1_untrained": untrained, "validation_top1": trained,
              "correspondences_per_pair": config.pretrain_pixels, "key": key}
    with atomic_path(path) as partial:
        torch.save({"state_dict": net.state_dict(), "record": record}, partial)
    return net, record


def _pretraining_key(config: ImageTrainConfig, train_scenes: list[str], validation_scene: str) -> str:
    """What a stage-1 network depends on: its settings, its scenes and their pre-flight images
    and depths (a dataset regenerated at the same path is another one)."""
    settings = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                if f.name.startswith("pretrain_")}
    digest = hashlib.sha256(json.dumps([settings, config.seed, sorted(train_scenes),
                                        validation_scene]).encode())
    for scene in sorted({*train_scenes, validation_scene}):
        directory = preflight_dir(Path(config.dataset), scene)
        for file in [directory / "views.json", *sorted((directory / "images").glob("*.png")),
                     *sorted((directory / "depth").glob("*.npz"))]:
            digest.update(file.name.encode() + file.read_bytes())
    return digest.hexdigest()


# --- stage 2: the branch --------------------------------------------------------------------


def scene_tokens(dataset: Path, scene: str, level: str, sample, features: ib.ImageFeatureNet,
                 maps_cache: dict, max_views: int, max_range: float) -> ib.PreflightTokens:
    """Pre-flight tokens of one (scene, level)'s sample points: the proxy and the recorded
    poses, as a deployed predictor has them."""
    from recon_core.geometry.visibility import RayCaster

    if scene not in maps_cache:
        maps_cache.clear()  # one scene's maps at a time
        images = [ib.read_rgb(Path(dataset) / p) for p in sample.preflight_image_paths]
        maps_cache[scene] = ib.feature_maps(features, images)
    mesh = trimesh.load(Path(dataset) / "scenes" / scene / f"proxy_{level}.ply", force="mesh")
    return ib.seen_tokens(maps_cache[scene], sample.preflight, sample.points, sample.normals,
                          RayCaster(mesh), max_range, max_views)


@dataclass
class BranchTable:
    """Stage 2's inputs: per point its spatial token and logit, its pre-flight tokens, target."""

    spatial_tokens: torch.Tensor
    spatial_logits: torch.Tensor
    targets: torch.Tensor
    file_id: torch.Tensor
    local: torch.Tensor
    """Point k of the table is point ``local[k]`` of its file (and of its file's tokens)."""
    level_tokens: list[ib.PreflightTokens]
    """One per (scene, proxy level): the trajectories of a level share their points."""
    tokens_of_file: list[int]
    """Index into level_tokens of each file."""
    files: list[dict]
    fewer_tokens: torch.Tensor
    fewer_logits: torch.Tensor
    """The spatial token and logit from a random half of each point's views (one kept)."""
    view_counts: torch.Tensor
    """Views of the flight that see each point (what the answers are floored by)."""

    def batch(self, points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded pre-flight tokens (B, K, TOKEN_DIM) and mask (B, K) of table points."""
        files = self.file_id[points].numpy()
        local = self.local[points].numpy()
        parts = [(np.nonzero(files == f)[0],
                  *self.level_tokens[self.tokens_of_file[f]].slots(local[files == f]))
                 for f in np.unique(files)]
        width = max(tokens.shape[1] for _, tokens, _ in parts)
        out = torch.zeros(len(points), width, ib.TOKEN_DIM)
        valid = torch.zeros(len(points), width, dtype=torch.bool)
        for rows, tokens, mask in parts:
            rows = torch.from_numpy(rows)
            out[rows, :tokens.shape[1]] = tokens
            valid[rows, :mask.shape[1]] = mask
        return out, valid

    def save(self, path: Path) -> None:
        with atomic_path(path) as partial:
            torch.save({"spatial_tokens": self.spatial_tokens, "spatial_logits": self.spatial_logits,
                        "targets": self.targets, "file_id": self.file_id, "local": self.local,
                        "level_tokens": [{"indptr": torch.from_numpy(t.indptr),
                                          "tokens": torch.from_numpy(t.tokens)} for t in self.level_tokens],
                        "tokens_of_file": self.tokens_of_file, "files": [e["file"] for e in self.files],
                        "fewer_tokens": self.fewer_tokens, "fewer_logits": self.fewer_logits,
                        "view_counts": self.view_counts},
                       partial)

    @classmethod
    def load(cls, path: Path, entries: list[dict]) -> BranchTable:
        stored = torch.load(path, weights_only=True)
        by_file = {e["file"]: e for e in entries}
        return cls(stored["spatial_tokens"], stored["spatial_logits"], stored["targets"],
                   stored["file_id"], stored["local"],
                   [ib.PreflightTokens(t["indptr"].numpy(), t["tokens"].numpy())
                    for t in stored["level_tokens"]],
                   list(stored["tokens_of_file"]), [by_file[f] for f in stored["files"]],
                   stored["fewer_tokens"], stored["fewer_logits"], stored["view_counts"])


def _table_key(config: ImageTrainConfig, entries: list[dict], spatial_path: Path,
               features: ib.ImageFeatureNet, seed: int) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps([sorted(e["sha256"] for e in entries), config.max_points_per_file,
                              config.branch.max_views, config.preflight_max_range, seed,
                              ib.TOKEN_DIM, ib.DISTINCTIVENESS_CELLS, "fewer views", "view counts"]).encode())
    digest.update(Path(spatial_path).read_bytes())
    for scene in sorted({e["scene"] for e in entries}):  # re-rendered images or new proxies
        files = sorted((Path(config.dataset) / "scenes" / scene).glob("proxy_*.ply"))
        files += sorted((preflight_dir(Path(config.dataset), scene) / "images").glob("*.png"))
        for path in files:
            stat = path.stat()
            digest.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    for value in features.state_dict().values():
        digest.update(value.detach().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def cached_branch_table(config: ImageTrainConfig, entries: list[dict], spatial, spatial_path: Path,
                        features, device: str, seed: int, desc: str) -> BranchTable:
    """build_branch_table, through a cache file keyed by all it depends on."""
    cache = Path(config.cache_dir or Path(config.out) / "cache")
    path = cache / f"branch_table_{_table_key(config, entries, spatial_path, features, seed)}.pt"
    if path.is_file():
        return BranchTable.load(path, entries)
    table = build_branch_table(config, entries, spatial, features, device, seed, desc)
    cache.mkdir(parents=True, exist_ok=True)
    table.save(path)
    return table


def build_branch_table(config: ImageTrainConfig, entries: list[dict], spatial, features,
                       device: str, seed: int, desc: str) -> BranchTable:
    from recon_core.prediction.learned import predict_points

    rng = np.random.default_rng(seed)
    halving = np.random.default_rng([seed, 1])  # its own stream: the points drawn stay the same
    maps_cache: dict = {}
    parts = {"tokens": [], "logits": [], "targets": [], "file": [], "local": [],
             "fewer_tokens": [], "fewer_logits": [], "view_counts": []}
    level_tokens, level_keys, tokens_of_file, files = [], [], [], []
    for entry in tqdm(sorted(entries, key=lambda e: (e["scene"], e["level"])), desc=desc, leave=False):
        sample = read_sample_file(Path(config.dataset), entry)
        if not len(sample.preflight_image_paths):
            raise ValueError(f"{entry['file']} has no pre-flight images: regenerate the dataset")
        key = (entry["scene"], entry["level"])
        if not level_keys or level_keys[-1] != key:
            level_tokens.append(scene_tokens(Path(config.dataset), *key, sample, features, maps_cache,
                                             config.branch.max_views, config.preflight_max_range))
            level_keys.append(key)
        labelled = np.nonzero(np.isfinite(sample.completeness))[0]
        if 0 < config.max_points_per_file < len(labelled):
            labelled = np.sort(rng.choice(labelled, config.max_points_per_file, replace=False))
        visibility = sample.visibility.rows(labelled)
        outputs, tokens = predict_points(spatial.net, sample.points[labelled], sample.normals[labelled],
                                         sample.views, visibility, 2048, device, with_tokens=True)
        fewer_outputs, fewer_tokens = predict_points(
            spatial.net, sample.points[labelled], sample.normals[labelled], sample.views,
            half_the_views(visibility, halving), 2048, device, with_tokens=True)
        parts["fewer_tokens"].append(torch.from_numpy(fewer_tokens).half())
        parts["fewer_logits"].append(torch.from_numpy(fewer_outputs[:, 1]))
        parts["tokens"].append(torch.from_numpy(tokens).half())
        parts["logits"].append(torch.from_numpy(outputs[:, 1]))
        parts["targets"].append(torch.from_numpy(sample.completeness[labelled].astype(np.float32)))
        parts["view_counts"].append(torch.from_numpy(visibility.counts()))
        parts["file"].append(torch.full((len(labelled),), len(files), dtype=torch.long))
        parts["local"].append(torch.from_numpy(labelled))
        tokens_of_file.append(len(level_tokens) - 1)
        files.append(entry)
    return BranchTable(torch.cat(parts["tokens"]), torch.cat(parts["logits"]),
                       torch.cat(parts["targets"]), torch.cat(parts["file"]),
                       torch.cat(parts["local"]), level_tokens, tokens_of_file, files,
                       torch.cat(parts["fewer_tokens"]), torch.cat(parts["fewer_logits"]),
                       torch.cat(parts["view_counts"]))


def half_the_views(visibility: Visibility, rng: np.random.Generator) -> Visibility:
    """Each point's views, a random half of them kept (its first always, where it has one)."""
    keep = rng.random(len(visibility.view_index)) < 0.5
    keep[visibility.indptr[:-1][visibility.counts() > 0]] = True
    return Visibility.from_pairs(visibility.point_index()[keep], visibility.view_index[keep],
                                 visibility.num_points, visibility.num_views)


def _predict_branch(branch: ib.ImageBranch, table: BranchTable, device: str,
                    fewer: bool = False) -> np.ndarray:
    """Logits of every table point (``fewer``: from the rows' halved view sets)."""
    spatial_tokens = table.fewer_tokens if fewer else table.spatial_tokens
    spatial_logits = table.fewer_logits if fewer else table.spatial_logits
    branch.eval()
    out = np.zeros(len(table.targets), np.float32)
    with torch.inference_mode():
        for points in np.array_split(np.arange(len(out)), max(1, len(out) // 1024)):
            tokens, valid = table.batch(points)
            delta = branch(spatial_tokens[points].to(device), tokens.to(device), valid.to(device))
            out[points] = (spatial_logits[points] + delta.cpu()).numpy()
    return out


def _file_spearman(values: np.ndarray, table: BranchTable, min_views: int) -> dict[str, float]:
    """Mean Spearman over the table's files, of ``values`` and of the spatial logits (both
    floored below ``min_views`` views, as the predictors answer)."""
    learned, images = [], []
    for f in range(len(table.files)):
        rows = (table.file_id == f).numpy()
        counts, truth = table.view_counts.numpy()[rows], table.targets.numpy()[rows]
        learned.append(spearman(floored_logits(table.spatial_logits.numpy()[rows], counts, min_views),
                                truth))
        images.append(spearman(floored_logits(values[rows], counts, min_views), truth))
    return {"val_spearman_learned": float(np.nanmean(learned)),
            "val_spearman_learned_images": float(np.nanmean(images))}


def train_images(config: ImageTrainConfig, resume: bool = True, command: str = "") -> dict:
    """Both stages (module docstring); writes learned_images.pt and its model card.
    ``resume``: continue stage 2 from its checkpoint (False: start it over)."""
    from recon_core.learning.config import TrainConfig
    from recon_core.learning.train import split_entries

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(config.device)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    spatial_path = Path(config.spatial_weights or SHIPPED_WEIGHTS)
    spatial = load_weights(spatial_path, device)
    ib.require_logistic_completeness(spatial, spatial_path)
    spatial_config = json.loads(spatial.training.get("config", "{}"))
    manifest = read_manifest(Path(config.dataset))
    training_scenes = {e["scene"] for e in manifest["samples"] if e["split"] == "train"}
    spatial_validation = set(spatial.training.get("validation_scenes", ()))
    validation_scenes = config.validation_scenes or tuple(
        sorted(spatial_validation) if spatial_validation and spatial_validation < training_scenes else ())
    splits = split_entries(manifest, TrainConfig(validation_scenes=tuple(validation_scenes)))
    train_scenes = sorted({e["scene"] for e in splits.train})
    validation_scene = sorted({e["scene"] for e in splits.validation})[0]
    started = time.perf_counter()
    features, feature_record = pretrain_features(config, train_scenes, validation_scene, out)
    for parameter in features.parameters():
        parameter.requires_grad_(False)
    train_table = cached_branch_table(config, splits.train, spatial, spatial_path, features, device,
                                      config.seed, "stage-2 training points")
    val_table = cached_branch_table(config, splits.validation, spatial, spatial_path, features, device,
                                    config.seed + 1, "stage-2 validation points")
    torch.manual_seed(config.seed)
    branch = ib.ImageBranch(dataclasses.replace(config.branch,
                                                spatial_width=spatial.net.config.width)).to(device)
    sample_tokens = np.concatenate([t.tokens[::10] for t in train_table.level_tokens])
    branch.token_mean.copy_(torch.from_numpy(sample_tokens.mean(0)))
    branch.token_std.copy_(torch.from_numpy(sample_tokens.std(0)).clamp_min(1e-6))
    optimizer = torch.optim.AdamW(branch.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    history, best, first_epoch, earlier_s = [], (-np.inf, None, 0), 0, 0.0
    identity = _resumable_part(config, _table_key(config, splits.train, spatial_path, features,
                                                  config.seed))
    checkpoint = out / CHECKPOINT
    if resume and checkpoint.is_file():
        stored = torch.load(checkpoint, map_location=device, weights_only=True)
        if stored["identity"] != identity:
            raise ValueError(f"{checkpoint} belongs to another configuration, spatial network or "
                             "dataset; use another out, or delete it to start stage 2 over")
        branch.load_state_dict(stored["branch"])
        optimizer.load_state_dict(stored["optimizer"])
        history, first_epoch = list(stored["history"]), stored["epoch"]
        best = (stored["best_score"], stored["best_state"], stored["best_epoch"])
        earlier_s = stored["stage2_seconds"]
        started -= earlier_s  # the record's time counts the epochs of the earlier runs too
        tqdm.write(f"image branch: resuming after epoch {first_epoch} ({checkpoint})")
    stage2_started = time.perf_counter() - earlier_s
    min_views = spatial.net.config.min_views
    baseline = _file_spearman(val_table.spatial_logits.numpy(), val_table, min_views)
    for epoch in range(first_epoch, config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        branch.train()
        total, seen, epoch_started = 0.0, 0, time.perf_counter()
        order = rng.permutation(len(train_table.targets))
        torch.manual_seed(int(rng.integers(2**31)))  # dropout, the same after a resume
        for points in tqdm(np.array_split(order, max(1, len(order) // config.batch_size)),
                           desc=f"image branch epoch {epoch + 1}/{config.epochs}", leave=False):
            tokens, valid = train_table.batch(points)
            delta = branch(train_table.spatial_tokens[points].to(device), tokens.to(device),
                           valid.to(device))
            logits = train_table.spatial_logits[points].to(device) + delta
            loss = F.binary_cross_entropy_with_logits(logits, train_table.targets[points].to(device))
            if config.monotone_weight:
                fewer = train_table.fewer_logits[points].to(device) + branch(
                    train_table.fewer_tokens[points].to(device), tokens.to(device), valid.to(device))
                loss = loss + config.monotone_weight * F.relu(fewer - logits).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(points)
            seen += len(points)
        val_logits = _predict_branch(branch, val_table, device)
        scores = _file_spearman(val_logits, val_table, min_views)
        rise = _predict_branch(branch, val_table, device, fewer=True) - val_logits
        scores["val_rises_with_fewer_views"] = float(np.mean(rise > 0.05))
        scores["val_mean_rise_with_fewer_views"] = float(np.mean(np.maximum(rise, 0.0)))
        row = {"epoch": epoch + 1, "train_loss": total / max(seen, 1), **scores,
               "epoch_seconds": time.perf_counter() - epoch_started}
        history.append(row)
        tqdm.write(f"image branch epoch {epoch + 1}: train {row['train_loss']:.4f}, validation "
                   f"Spearman {scores['val_spearman_learned_images']:.3f} (spatial alone "
                   f"{scores['val_spearman_learned']:.3f})")
        if scores["val_spearman_learned_images"] > best[0]:
            best = (scores["val_spearman_learned_images"],
                    {k: v.detach().clone() for k, v in branch.state_dict().items()}, epoch + 1)
        save_payload(checkpoint, {
            "identity": identity, "epoch": epoch + 1, "branch": branch.state_dict(),
            "optimizer": optimizer.state_dict(), "history": history, "best_score": best[0],
            "best_state": best[1], "best_epoch": best[2],
            "stage2_seconds": time.perf_counter() - stage2_started})
        write_log(out, history)
    if best[1] is None:
        raise ValueError(f"{checkpoint}: no epoch to keep (epochs {config.epochs})")
    branch.load_state_dict(best[1])
    stage2_seconds = time.perf_counter() - stage2_started
    record = {"manifest_sha256": manifest_hash(manifest), "dataset": str(config.dataset),
              "spatial_weights": str(spatial_path) if config.spatial_weights else
              "the shipped learned.pt", "train_scenes": train_scenes,
              "validation_scenes": sorted({e["scene"] for e in splits.validation}),
              "test_scenes": sorted({e["scene"] for e in splits.test}),
              "feature_network": feature_record, "best_epoch": best[2],
              "val_spearman_learned_images": best[0],
              "val_spearman_learned": baseline["val_spearman_learned"],
              "history": json.dumps(history), "seconds": time.perf_counter() - started,
              "stage2_epochs_per_hour": len(history) / max(stage2_seconds, 1e-9) * 3600,
              "train_points": len(train_table.targets), "device": device,
              "threads": torch.get_num_threads(),
              "machine": describe_machine(),
              "torch": str(torch.__version__), "command": command,
              "preflight_max_range": config.preflight_max_range,
              "spatial_phase1_levels": spatial_config.get("phase1_levels", ["fine", "inter"]),
              "config": json.dumps(dataclasses.asdict(config))}
    ib.save_image_weights(out / WEIGHTS, spatial_path, features, branch, record)
    write_model_card(out / MODEL_CARD, record)
    return record


def _resumable_part(config: ImageTrainConfig, table_key: str) -> str:
    """What a stage-2 checkpoint must match to be continued: the settings that shape the
    training (not the epoch count, where it runs, or where files go) and the training table
    (its key covers the dataset files, the spatial network and the feature network)."""
    data = json.loads(json.dumps(dataclasses.asdict(config)))
    for name in ("epochs", "out", "threads", "device", "cache_dir", "feature_weights"):
        data.pop(name)
    return json.dumps({"config": data, "train_table": table_key}, sort_keys=True)


def write_log(out: Path, history: list[dict]) -> None:
    """Stage 2's CSV log and a PNG of its learning curves."""
    from recon_core.learning.train import write_rows_csv

    write_rows_csv(out / LOG_CSV, history)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [row["epoch"] for row in history]
    figure, (losses, ranks) = plt.subplots(1, 2, figsize=(10, 4))
    losses.plot(epochs, [row["train_loss"] for row in history])
    losses.set(xlabel="epoch", ylabel="binary cross entropy (+ monotone penalty)", title="training loss")
    ranks.plot(epochs, [row["val_spearman_learned_images"] for row in history], label="learned_images")
    ranks.plot(epochs, [row["val_spearman_learned"] for row in history], ":", label="spatial alone")
    ranks.set(xlabel="epoch", ylabel="Spearman", title="validation completeness rank correlation")
    ranks.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out / CURVES_PNG, dpi=100)
    plt.close(figure)


def write_model_card(path: Path, record: dict) -> None:
    feature = record["feature_network"]
    timing = (f"{record['seconds'] / 60:.1f} min, {record['train_points']} stage-2 training points, "
              f"stage 2 at {record['stage2_epochs_per_hour']:.1f} epochs/hour (fp32)")
    history = "\n".join(f"| {r['epoch']} | {r['train_loss']:.4f} | {r['val_spearman_learned_images']:.3f} |"
                        for r in json.loads(record["history"]))
    path.write_text(f"""# Model card: learned reconstructability with pre-flight images

Weights: `{WEIGHTS}` (torch.load(weights_only=True)): the frozen spatial network
(`{record['spatial_weights']}`), the image feature network and the image branch.

| | |
|---|---|
| dataset | `{record['dataset']}`, manifest hash `{record['manifest_sha256']}` |
| training scenes | {', '.join(record['train_scenes'])} |
| validation | {', '.join(record['validation_scenes'])} |
| test scenes (never read in training) | {', '.join(record['test_scenes'])} |
| command | `{record['command']}` |
| time | {timing} |
| machine | {record['machine']}, torch {record['torch']}, {record['device']}, {record['threads']} threads |

Feature network (stage 1): {feature['steps']} steps in {feature['seconds'] / 60:.1f} min on
{', '.join(feature['scenes'])}. Top-1 matching accuracy among {feature['correspondences_per_pair']}
correspondences per image pair of the validation scene ({feature['validation_scene']}):
{feature['validation_top1']:.3f}, against {feature['validation_top1_untrained']:.3f} untrained.

Branch (stage 2), validation Spearman of completeness (mean over the validation files; the
spatial network alone: {record['val_spearman_learned']:.3f}); epoch {record['best_epoch']} was kept:

| epoch | train loss | learned_images |
|---|---|---|
{history}

Test-split numbers come from `recon eval predictor --dataset DIR --image-weights {WEIGHTS}`.
""", encoding="utf-8")
