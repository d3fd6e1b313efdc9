"""Error codes shared by the core and the ROS interfaces (values match the .srv constants)."""

from __future__ import annotations

from enum import IntEnum


class PredictionErrorCode(IntEnum):
    """Mirrors recon_interfaces/srv/PredictReconstructability response constants."""

    OK = 0
    INVALID_REQUEST = 1
    NO_PROXY = 2
    MODEL_UNAVAILABLE = 3
    TOO_LARGE = 4
    UNKNOWN_PREDICTOR = 5
    INTERNAL_ERROR = 255


class PredictionError(Exception):
    """A request that cannot be answered, with the code to answer it with."""

    def __init__(self, code: PredictionErrorCode, message: str):
        super().__init__(message)
        self.code = code
        self.message = message
