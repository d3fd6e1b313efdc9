"""Training tables: every sample file's point-view features, computed once and cached.

A table is CSR over points: point i's views are rows indptr[i]:indptr[i+1] of ``features``
(float16; at most NetworkConfig.max_views per point, subsampled as at inference), with its
targets and the identity of its sample file. The cache file is keyed by the manifest's
checksums and the feature version, so a regenerated dataset or new features rebuild it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from recon_core.atomic_files import atomic_path
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.visibility import Visibility
from recon_core.prediction.features import FEATURE_VERSION, point_view_features
from recon_core.prediction.learned import view_slots


@dataclass
class SampleFile:
    """One labelled sample file, read by key (newer keys are optional)."""

    entry: dict
    """Its manifest entry (file, scene, family, level, trajectory, split, ...)."""
    points: np.ndarray
    normals: np.ndarray
    views: ViewSet
    visibility: Visibility
    accuracy: np.ndarray
    completeness: np.ndarray
    smith: np.ndarray
    visible_count: np.ndarray
    preflight_image_paths: list[str]
    """Pre-flight images of the scene (empty in files written before they were recorded)."""
    preflight: ViewSet | None = None
    """The pre-flight images' recorded poses (None without pre-flight images)."""


def read_manifest(dataset: Path) -> dict:
    path = Path(dataset) / "manifest.json"
    if not path.is_file():
        raise ValueError(f"{dataset} has no manifest.json (generate it with recon sim generate)")
    return json.loads(path.read_text())


def manifest_hash(manifest: dict) -> str:
    """One checksum of the dataset: the sorted sample-file checksums."""
    digest = hashlib.sha256()
    for entry in sorted(manifest["samples"], key=lambda e: e["file"]):
        digest.update(f"{entry['file']}:{entry['sha256']}\n".encode())
    return digest.hexdigest()


def read_sample_file(dataset: Path, entry: dict) -> SampleFile:
    with np.load(Path(dataset) / entry["file"]) as data:
        width, height, fx, fy, cx, cy = (float(v) for v in data["camera"])
        camera = CameraModel(int(width), int(height), fx, fy, cx, cy)
        views = ViewSet.from_quaternions(data["view_positions"], data["view_quaternions"], camera)
        visibility = Visibility(data["incidence_indptr"].astype(np.int64),
                                data["incidence_views"].astype(np.int32), len(views))
        preflight = [str(p) for p in data["preflight_image_paths"]] \
            if "preflight_image_paths" in data.files else []
        preflight_views = ViewSet.from_quaternions(data["preflight_view_positions"],
                                                   data["preflight_view_quaternions"], camera) \
            if preflight else None
        return SampleFile(entry, data["points"].astype(np.float64),
                          data["normals"].astype(np.float64), views, visibility,
                          data["accuracy_target"].astype(np.float64),
                          data["completeness_target"].astype(np.float64),
                          data["smith"].astype(np.float64), data["visible_count"].astype(np.float64),
                          preflight, preflight_views)


@dataclass
class PointTable:
    """Features and targets of many points (see the module docstring)."""

    features: torch.Tensor
    """(pairs, F) float16."""
    indptr: torch.Tensor
    """(N + 1,) int64."""
    accuracy: torch.Tensor
    """(N,) float32, NaN where the point has no phase-1 label."""
    completeness: torch.Tensor
    """(N,) float32 in [0, 1]."""
    file_id: torch.Tensor
    """(N,) int64 index into ``files``."""
    files: list[dict]
    """The manifest entries, in file_id order."""

    def __len__(self) -> int:
        return len(self.indptr) - 1

    @property
    def counts(self) -> torch.Tensor:
        return self.indptr[1:] - self.indptr[:-1]

    def file_points(self, file_index: int) -> torch.Tensor:
        return torch.nonzero(self.file_id == file_index).ravel()

    def subset(self, points: torch.Tensor) -> PointTable:
        """The table of some points (rows gathered, files kept)."""
        counts = self.counts[points]
        indptr = torch.zeros(len(points) + 1, dtype=torch.int64)
        torch.cumsum(counts, 0, out=indptr[1:])
        rows = _rows_of(self.indptr[points], counts)
        return PointTable(self.features[rows], indptr, self.accuracy[points],
                          self.completeness[points], self.file_id[points], self.files)

    def batch(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded (B, K, F) float32 features and (B, K) valid mask of some points."""
        counts = self.counts[points]
        slots = max(1, int(counts.max()) if len(counts) else 1)
        j = torch.arange(slots)[None, :]
        valid = j < counts[:, None]
        index = torch.where(valid, self.indptr[points][:, None] + j, 0)
        return self.features[index].float() * valid[..., None], valid


def _rows_of(starts: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    offsets = torch.arange(int(counts.sum())) - torch.repeat_interleave(
        torch.cumsum(counts, 0) - counts, counts)
    return torch.repeat_interleave(starts, counts) + offsets


def file_table(sample: SampleFile, max_views: int) -> tuple[np.ndarray, np.ndarray]:
    """(pairs, F) features of the kept view slots and their CSR indptr."""
    index, valid = view_slots(sample.visibility.indptr, max_views)
    rows = index[valid]
    counts = valid.sum(axis=1)
    pair_points = np.repeat(np.arange(len(counts)), counts)
    features = point_view_features(sample.points, sample.normals, sample.views, pair_points,
                                   sample.visibility.view_index[rows])
    indptr = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    return features, indptr


def build_table(dataset: Path, entries: list[dict], max_views: int,
                cache_dir: Path | None = None) -> PointTable:
    """The table of these manifest entries (in the order of their file names, whatever the
    order given: the cache key does not see it, and file_id indexes ``files``), from the cache
    when it is current."""
    entries = sorted(entries, key=lambda e: e["file"])
    key = hashlib.sha256(json.dumps(
        [FEATURE_VERSION, max_views, [(e["file"], e["sha256"]) for e in entries]]).encode()
    ).hexdigest()[:16]
    cache = Path(cache_dir) / f"table_{key}.pt" if cache_dir else None
    if cache is not None and cache.is_file():
        stored = torch.load(cache, weights_only=True)
        return PointTable(**stored, files=entries)
    features, indptrs, accuracy, completeness, file_ids = [], [], [], [], []
    offset = 0
    for file_index, entry in enumerate(tqdm(entries, desc="feature tables", leave=False)):
        sample = read_sample_file(dataset, entry)
        pair_features, indptr = file_table(sample, max_views)
        features.append(pair_features.astype(np.float16))
        indptrs.append(indptr[1:] + offset)
        offset += len(pair_features)
        accuracy.append(sample.accuracy.astype(np.float32))
        completeness.append(sample.completeness.astype(np.float32))
        file_ids.append(np.full(len(sample.points), file_index, dtype=np.int64))
    arrays = {
        "features": torch.from_numpy(np.concatenate(features)),
        "indptr": torch.from_numpy(np.concatenate([np.zeros(1, np.int64), *indptrs])),
        "accuracy": torch.from_numpy(np.concatenate(accuracy)),
        "completeness": torch.from_numpy(np.concatenate(completeness)),
        "file_id": torch.from_numpy(np.concatenate(file_ids)),
    }
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(cache) as partial:
            torch.save(arrays, partial)
    return PointTable(**arrays, files=entries)
