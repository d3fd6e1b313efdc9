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


class PlanningErrorCode(IntEnum):
    """Mirrors recon_interfaces/action/PlanAcquisition result constants."""

    OK = 0
    INVALID_REQUEST = 1
    NO_PROXY = 2
    UNKNOWN_PLANNER = 3
    PREDICTOR_FAILED = 4
    NO_FEASIBLE_PLAN = 5
    CANCELED = 6
    NO_PLAN = 7
    """ReplanMission only: no plan was made on this server, so there is nothing to re-plan."""
    UNKNOWN_PREDICTOR = 8
    """PlanAcquisition: no predictor of that name is registered."""
    INTERNAL_ERROR = 255


class PlanningError(Exception):
    """A plan that cannot be produced, with the result code to report."""

    def __init__(self, code: PlanningErrorCode, message: str):
        super().__init__(message)
        self.code = code
        self.message = message
