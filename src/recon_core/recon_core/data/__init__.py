"""Scenes bundled with the package, so demos and tests run from any clone."""

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent
DEN_HAAG = DATA_DIR / "DenHaag_01.city.json.zip"
"""A real LoD2 city model of The Hague (844 buildings and terrain, CityJSON 2.0, EPSG:7415)."""
