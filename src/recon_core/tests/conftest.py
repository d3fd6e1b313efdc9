from pathlib import Path

import pytest

from recon_core.data import DEN_HAAG


@pytest.fixture(scope="session")
def den_haag_path() -> Path:
    if not DEN_HAAG.exists():
        pytest.fail(f"the bundled Den Haag model is missing: {DEN_HAAG}")
    return DEN_HAAG
