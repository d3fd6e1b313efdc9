"""EGM96 geoid separation against NGA's published EGM96 test points (the values GeographicLib's
GeoidEval documentation lists for the full spherical-harmonic model)."""

from pathlib import Path

import numpy as np
import pytest

from recon_core.geometry.geoid import Geoid, GeoidUnavailable, find_grid

# (latitude, longitude east, N in metres)
NGA_EGM96_TEST_POINTS = [(38.6281550, 269.7791550, -31.628), (-14.6212170, 305.0211140, -2.969),
                         (46.8743190, 102.4487290, -43.575), (-23.6174460, 133.8747120, 15.871),
                         (38.6254730, 359.9995000, 50.066), (-0.4667440, 0.0023000, 17.329)]


@pytest.fixture(scope="module")
def geoid():
    return Geoid()


def test_separation_matches_the_published_egm96_values(geoid):
    lat, lon, expected = np.array(NGA_EGM96_TEST_POINTS).T
    # The 15' grid's bilinear interpolation against the full model: a few centimetres.
    np.testing.assert_allclose(geoid.separation(lat, lon), expected, atol=0.1)


def test_msl_and_ellipsoid_heights_round_trip(geoid):
    lat, lon, msl = 52.08, 4.31, 61.5     # over Den Haag, where N is about +43 m
    ellipsoid = geoid.msl_to_ellipsoid(lat, lon, msl)
    assert 40.0 < ellipsoid - msl < 47.0
    assert geoid.ellipsoid_to_msl(lat, lon, ellipsoid) == pytest.approx(msl, abs=1e-6)


def test_bad_input_and_a_missing_grid_are_clear_errors(geoid, tmp_path):
    with pytest.raises(ValueError, match="latitude"):
        geoid.separation(91.0, 0.0)
    with pytest.raises(ValueError, match="latitude"):
        geoid.separation(float("nan"), 0.0)
    with pytest.raises(GeoidUnavailable, match="proj-data"):
        find_grid("no_such_geoid.gtx")
    # An explicit path is taken as it is: a copy under a name no search folder holds.
    copy = tmp_path / "other_name.gtx"
    copy.write_bytes(Path(geoid.path).read_bytes())
    assert Path(find_grid(copy)) == copy
