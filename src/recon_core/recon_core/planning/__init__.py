"""Planners, one registry, and the pipeline every caller (CLI, node, tests) shares.

A new planner is one decorated function::

    @register_planner("name", "what it does")
    def plan_name(context: PlanningContext, request: PlanRequest, progress: Progress) -> ViewSet

It proposes viewpoints; :func:`plan_acquisition` then applies the safety constraints, the
image and flight-time limits, and orders the views into a tour.
"""

from recon_core.planning.pipeline import (
                                          PLANNERS,
                                          PlanningContext,
                                          PlanRequest,
                                          PlanResult,
                                          Progress,
                                          plan_acquisition,
                                          register_planner,
)

# Importing the planner modules registers them.
from recon_core.planning import oblique_planner  # noqa: E402,F401  isort: skip

__all__ = ["PLANNERS", "PlanningContext", "PlanRequest", "PlanResult", "Progress",
           "plan_acquisition", "register_planner"]
