import numpy as np
import pytest

from recon_core.metrics import quality_from_distances, reconstruction_quality, spearman


def test_spearman_ranks_and_nan_handling():
    x = np.arange(10.0)
    assert spearman(x, x ** 3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    y = x.copy()
    y[3] = np.nan
    assert spearman(x, y) == pytest.approx(1.0)
    assert np.isnan(spearman(x, np.ones(10)))


def test_quality_on_shifted_cloud():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 10, (5000, 3))
    recon = truth[:2500] + np.array([0.0, 0.0, 0.02])  # half the scene, 2 cm off
    q = reconstruction_quality(recon, truth, threshold=0.05)
    assert q.precision == pytest.approx(1.0)
    assert 0.45 < q.recall < 0.6
    assert q.accuracy[90] == pytest.approx(0.02, abs=0.005)
    assert q.completeness[95] > 0.05
    # Worked by hand: all of the cloud is right and about half the truth is found (another
    # truth point lies within 5 cm of a reconstructed one with a chance of ~0.3 %), so
    # F = 2 x 1 x 0.5 / 1.5 = 0.667.
    assert q.f_score == pytest.approx(2.0 / 3.0, abs=0.01)


def test_percentiles_beyond_the_search_radius_are_infinite_not_nan():
    completeness = np.r_[np.linspace(0.0, 0.1, 60), np.full(40, np.inf)]  # 40 % never found
    quality = quality_from_distances(np.linspace(0.0, 0.1, 50), completeness, threshold=0.05)
    assert quality.completeness[70] == np.inf and quality.completeness[95] == np.inf
    assert 0.0 < quality.accuracy[90] < 0.1
    assert quality.recall == pytest.approx(0.3)
