"""The core's error codes mirror the interfaces' constants: a node answers ``int(error.code)``,
so a code that differs between recon_core/errors.py and msg_defs/ would reach clients under
another name. Checked on the .action/.srv files and on the generated Python classes."""

from __future__ import annotations

import re

import pytest
from ros_helpers import REPO

from recon_core.errors import PlanningErrorCode, PredictionErrorCode


def result_constants(path) -> dict[str, int]:
    """``uint8 NAME=VALUE`` lines of the response/result part (after the first ---)."""
    response = path.read_text().split("---")[1]
    return {name: int(value) for name, value in re.findall(r"^uint8 (\w+)=(\d+)", response, re.M)}


@pytest.mark.parametrize("interface, kind, enum", [
    ("PlanAcquisition", "action", PlanningErrorCode),
    ("ReplanMission", "action", PlanningErrorCode),
    ("PredictReconstructability", "srv", PredictionErrorCode),
])
def test_error_codes_match_the_interfaces(interface, kind, enum):
    import importlib

    constants = result_constants(REPO / "msg_defs" / kind / f"{interface}.{kind}")
    assert {"OK", "INTERNAL_ERROR"} <= set(constants)
    generated = getattr(importlib.import_module(f"recon_interfaces.{kind}"), interface)
    answer = generated.Result if kind == "action" else generated.Response
    for name, value in constants.items():
        assert enum[name] == value, name
        assert getattr(answer, name) == value, name
    if interface != "ReplanMission":  # a re-plan cannot fail in every way a plan can
        assert {code.name for code in enum} - set(constants) <= {"NO_PLAN"}
