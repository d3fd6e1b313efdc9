"""Sample points with normals on a proxy surface."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass
class SamplePoints:
    """N points on a mesh: positions (N, 3), unit normals (N, 3), the face each lies on."""

    positions: np.ndarray
    normals: np.ndarray
    face_index: np.ndarray

    def __len__(self) -> int:
        return len(self.positions)

    def subset(self, keep: np.ndarray) -> SamplePoints:
        """The points selected by a boolean mask or an index array."""
        return SamplePoints(self.positions[keep], self.normals[keep], self.face_index[keep])


def sample_surface(mesh: trimesh.Trimesh, spacing: float, seed: int = 0,
                   max_points: int = 2_000_000) -> SamplePoints:
    """Area-weighted points about ``spacing`` metres apart, reproducible by ``seed``.

    Draws eight times the expected count uniformly over the area, then keeps, in each cube of
    side ``spacing``, the candidate nearest the cube's centre: about one point per spacing^2
    of surface, spread like a lattice instead of clumped like plain random samples.
    """
    if not spacing > 0:
        raise ValueError(f"sample spacing must be positive, got {spacing}")
    expected = mesh.area / (spacing * spacing)
    if expected > max_points:
        raise ValueError(f"spacing {spacing} m gives ~{int(expected)} points on "
                         f"{mesh.area:.0f} m^2, over the limit of {max_points}")
    count = max(int(np.ceil(8.0 * expected)), 1)
    candidates, candidate_faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    cells = np.floor(candidates / spacing)
    offset = np.linalg.norm(candidates / spacing - (cells + 0.5), axis=1)
    _, cell_id = np.unique(cells.astype(np.int64), axis=0, return_inverse=True)
    order = np.lexsort((offset, cell_id.ravel()))
    first = np.ones(len(order), dtype=bool)
    first[1:] = cell_id.ravel()[order][1:] != cell_id.ravel()[order][:-1]
    keep = order[first]
    positions, face_index = candidates[keep], candidate_faces[keep]
    order = np.lexsort((positions[:, 2], positions[:, 1], positions[:, 0]))
    positions, face_index = positions[order], face_index[order]
    normals = mesh.face_normals[face_index]
    return SamplePoints(np.asarray(positions), np.asarray(normals), np.asarray(face_index))
