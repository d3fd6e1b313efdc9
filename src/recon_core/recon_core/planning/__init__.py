"""Planners, one registry, and the pipeline every caller (CLI, node, tests) shares.

A new planner is one decorated function::

    @register_planner("name", "what it does", NameConfig, fits_budget=True)
    def plan_name(context: PlanningContext, request: PlanRequest, config: NameConfig,
                  progress: Progress) -> ViewSet

``NameConfig`` is a dataclass with a docstring per field: its parameters, set by name from the
CLI, config/*.yaml or the PlanAcquisition goal. The planner proposes viewpoints, guided by
``context.evaluator(request.predictor, request.camera, progress.check_canceled)`` (incremental predicted
reconstructability); :func:`plan_acquisition` then applies the safety constraints, the image
and flight-time limits, orders the views into a tour whose legs keep the clearance, and scores
the plan.
"""

from recon_core.planning.pipeline import (
                                          PLANNERS,
                                          PlanningContext,
                                          PlanRequest,
                                          PlanResult,
                                          Progress,
                                          plan_acquisition,
                                          register_planner,
                                          with_takeoff_home,
)

# Importing the planner modules registers them.
from recon_core.planning import oblique_planner  # noqa: E402,F401  isort: skip
from recon_core.planning import smith_planner  # noqa: E402,F401  isort: skip
from recon_core.planning import zhou_planner  # noqa: E402,F401  isort: skip
from recon_core.planning import iterative_planner  # noqa: E402,F401  isort: skip

__all__ = ["PLANNERS", "PlanningContext", "PlanRequest", "PlanResult", "Progress",
           "plan_acquisition", "register_planner", "with_takeoff_home"]
