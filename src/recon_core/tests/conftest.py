import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
SHARED = Path(os.environ.get("RECON_SHARED", REPO.parent / "shared"))
DEN_HAAG = SHARED / "data" / "DenHaag_01.city.json.zip"


@pytest.fixture(scope="session")
def den_haag_path() -> Path:
    if not DEN_HAAG.exists():
        pytest.fail(f"the bundled Den Haag model is missing: {DEN_HAAG}")
    return DEN_HAAG
