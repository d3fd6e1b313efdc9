import numpy as np
import pytest
import trimesh

from recon_core.geometry.sampling import sample_surface


def test_spacing_sets_density_and_spread():
    plane = trimesh.Trimesh([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]],
                            [[0, 1, 2], [0, 2, 3]])
    samples = sample_surface(plane, spacing=2.0, seed=1)
    assert len(samples) == pytest.approx(2500, rel=0.15)
    from scipy.spatial import cKDTree
    nearest = cKDTree(samples.positions).query(samples.positions, k=2)[0][:, 1]
    assert np.median(nearest) > 1.0  # no clumps, unlike plain random sampling
    # No gaps: every point of a fine grid has a sample within 2.5 spacings.
    grid = np.stack(np.meshgrid(np.arange(5, 95, 3.0), np.arange(5, 95, 3.0)), -1).reshape(-1, 2)
    gaps = cKDTree(samples.positions[:, :2]).query(grid)[0]
    assert gaps.max() < 5.0


def test_reproducible_by_seed_and_normals_on_faces():
    box = trimesh.creation.box((10, 10, 10))
    a = sample_surface(box, 1.0, seed=3)
    b = sample_surface(box, 1.0, seed=3)
    c = sample_surface(box, 1.0, seed=4)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.array_equal(a.positions, c.positions) or len(a) != len(c)
    # Each point lies on a box face, so one coordinate is +-5 (the others inside, away from
    # the edges): its normal is that axis, outwards, worked from the position alone.
    away_from_edges = (np.sort(np.abs(a.positions), axis=1)[:, 1] < 4.9)
    axis = np.argmax(np.abs(a.positions), axis=1)
    expected = np.zeros_like(a.positions)
    expected[np.arange(len(a)), axis] = np.sign(a.positions[np.arange(len(a)), axis])
    assert away_from_edges.sum() > 0.9 * len(a)
    np.testing.assert_allclose(a.normals[away_from_edges], expected[away_from_edges], atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", a.positions, a.normals), 5.0, atol=1e-9)


def test_rejects_bad_spacing():
    box = trimesh.creation.box((10, 10, 10))
    with pytest.raises(ValueError):
        sample_surface(box, 0.0)
    with pytest.raises(ValueError, match="over the limit"):
        sample_surface(box, 0.001)
