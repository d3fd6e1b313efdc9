import numpy as np
import pytest
from helpers import ground_plane, views_on_arc

from recon_core.errors import PredictionError
from recon_core.errors import PredictionErrorCode as Code
from recon_core.geometry.sampling import sample_surface
from recon_core.prediction.models import SHIPPED_WEIGHTS
from recon_core.prediction.predictors import (
    PREDICTORS,
    PredictionEngine,
    RequestLimits,
    default_predictor,
    parse_request,
    register_predictor,
)

CAMERA = {"width": 800, "height": 600, "fx": 700.0, "fy": 700.0, "cx": 400.0, "cy": 300.0}
GOOD = dict(points_flat=[0, 0, 0], normals_flat=[0, 0, 2], view_positions_flat=[0, 0, 30],
            view_orientations_flat=[1, 0, 0, 0], camera=CAMERA, max_range=0.0)


def code_of(**changes):
    with pytest.raises(PredictionError) as error:
        parse_request(**(GOOD | changes), limits=RequestLimits(max_points=10, max_views=3))
    return error.value.code


def test_good_request_parses_and_normalises():
    points, normals, views, max_range = parse_request(**GOOD, limits=RequestLimits())
    np.testing.assert_allclose(normals, [[0, 0, 1]])
    assert len(views) == 1 and max_range is None
    empty = parse_request(**(GOOD | dict(points_flat=[], normals_flat=[])), limits=RequestLimits())
    assert empty[0] is None and empty[1] is None


@pytest.mark.parametrize("changes, code", [
    (dict(points_flat=[0, 0]), Code.INVALID_REQUEST),
    (dict(points_flat=[0, 0, float("nan")]), Code.INVALID_REQUEST),
    (dict(normals_flat=[]), Code.INVALID_REQUEST),
    (dict(normals_flat=[0, 0, 0]), Code.INVALID_REQUEST),
    (dict(view_positions_flat=[], view_orientations_flat=[]), Code.INVALID_REQUEST),
    (dict(view_orientations_flat=[0, 0, 0, 3]), Code.INVALID_REQUEST),
    (dict(view_positions_flat=[0, 0, 30, 1, 1, 1]), Code.INVALID_REQUEST),
    (dict(view_positions_flat=[0, 0, float("inf")]), Code.INVALID_REQUEST),
    (dict(camera=CAMERA | {"fx": 0.0}), Code.INVALID_REQUEST),
    (dict(camera={"width": 800}), Code.INVALID_REQUEST),
    (dict(max_range=-1.0), Code.INVALID_REQUEST),
    (dict(max_range=float("nan")), Code.INVALID_REQUEST),
    (dict(max_range=5000.0), Code.INVALID_REQUEST),
    (dict(points_flat=[0.0] * 33, normals_flat=[0, 0, 1] * 11), Code.TOO_LARGE),
    (dict(view_positions_flat=[0, 0, 30] * 4, view_orientations_flat=[1, 0, 0, 0] * 4),
     Code.TOO_LARGE),
])
def test_bad_requests_get_codes(changes, code):
    assert code_of(**changes) == code


def test_engine_codes_and_default_samples():
    views = views_on_arc([0, 0, 0], 30.0, [-20, 0, 20])
    with pytest.raises(PredictionError) as error:
        PredictionEngine().predict("smith", None, None, views)
    assert error.value.code == Code.NO_PROXY
    plane = ground_plane(40.0)
    engine = PredictionEngine(plane, sample_surface(plane, 4.0))
    with pytest.raises(PredictionError) as error:
        engine.predict("no_such_model", None, None, views)
    assert error.value.code == Code.UNKNOWN_PREDICTOR
    result = engine.predict("visible_count", None, None, views)
    assert len(result.values) == len(engine.samples) and result.values.max() == 3
    near = engine.predict("visible_count", None, None, views, max_range=10.0)
    assert near.values.max() == 0  # views are 30 m away


def test_registry_is_one_entry_per_predictor(monkeypatch, tmp_path):
    from recon_core.prediction import predictors

    assert {"smith", "visible_count", "learned"} <= set(PREDICTORS)
    assert SHIPPED_WEIGHTS.is_file() and default_predictor() == "learned"  # the weights ship
    monkeypatch.setattr(predictors, "SHIPPED_WEIGHTS", tmp_path / "absent.pt")
    assert default_predictor() == "smith"  # a checkout without them falls back
    with pytest.raises(ValueError, match="twice"):
        register_predictor("smith", "duplicate")(object)
