"""How long a plan takes to answer a cancel sent during the learned predictor's first load
(torch and the weights, seconds). Run it in a fresh process, as a node's first goal would be:

    .venv/bin/python bench/cancel_latency.py 0.5     # cancel 0.5 s after the start

The scene is the planner tests' downtown (nine 50 m towers on a 36 m grid) sampled at 8 m; the
plan is zhou2020 with the learned predictor and 40 images. Prints the seconds from the cancel
to the answer."""

import sys
import time

import numpy as np
import trimesh

from recon_core.errors import PlanningError
from recon_core.geometry.camera import CameraModel
from recon_core.geometry.sampling import sample_surface
from recon_core.planning import PlanningContext, PlanRequest, Progress, plan_acquisition
from recon_core.planning.constraints import FlightConstraints, safe_takeoff_point

TOWERS = [((x, y, 26.0), (16.0, 16.0, 50.0)) for x in (-36, 0, 36) for y in (-36, 0, 36)]
DOWNTOWN = [((0, 0, 0.5), (150, 150, 1))] + TOWERS


def main(cancel_after_s: float) -> None:
    mesh = trimesh.util.concatenate([trimesh.creation.box(size).apply_translation(centre)
                                     for centre, size in DOWNTOWN])
    context = PlanningContext(mesh, sample_surface(mesh, 8.0))
    home = safe_takeoff_point(context.safety, 5.0, 45.0, near=(-70.0, -70.0))
    request = PlanRequest(camera=CameraModel.from_hfov(640, 480, 70.0), planner="zhou2020",
                          predictor="learned", home=np.asarray(home),
                          constraints=FlightConstraints(5.0, 45.0, 5.0, max_images=40))
    cancel_at = time.monotonic() + cancel_after_s
    try:
        plan_acquisition(context, request, Progress(canceled=lambda: time.monotonic() > cancel_at))
        print(f"cancel at {cancel_after_s} s: the plan finished first")
    except PlanningError as error:
        print(f"cancel at {cancel_after_s} s: answered {time.monotonic() - cancel_at:.2f} s later "
              f"({error.code.name})")


if __name__ == "__main__":
    main(float(sys.argv[1]) if sys.argv[1:] else 0.5)
