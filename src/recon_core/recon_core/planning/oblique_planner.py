"""Registry entry of the industry oblique grid."""

from __future__ import annotations

from recon_core.geometry.camera import ViewSet
from recon_core.planning.oblique import plan_oblique_grid
from recon_core.planning.pipeline import PlanningContext, PlanRequest, Progress, register_planner


@register_planner("oblique", "industry oblique grid: nadir + 4 obliques per station")
def plan_oblique(context: PlanningContext, request: PlanRequest, progress: Progress) -> ViewSet:
    return plan_oblique_grid(context.mesh, request.camera, request.grid)
