"""The ``recon`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from recon_core.errors import PredictionError
from recon_core.meshes import SceneLoadError, load_scene
from recon_core.predictors import PREDICTORS, PredictionEngine
from recon_core.sampling import sample_surface
from recon_core.views_io import load_views


def _crop_arg(text: str) -> tuple[float, float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError("crop is xmin,ymin,xmax,ymax")
    return tuple(parts)


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--proxy", required=True, type=Path,
                        help="proxy mesh (OBJ/PLY/STL/GLB), CityJSON (.city.json/.zip) or "
                             "GeoJSON footprints")
    parser.add_argument("--crop", type=_crop_arg, default=None,
                        help="xmin,ymin,xmax,ymax in the file's coordinates (CityJSON: its CRS)")
    parser.add_argument("--crop-size", type=float, default=None,
                        help="keep a square block of this side (m) around the model centre")


def cmd_predict(args: argparse.Namespace) -> int:
    scene = load_scene(args.proxy, crop=args.crop, crop_size=args.crop_size)
    views = load_views(args.views)
    if args.points is not None:
        table = np.load(args.points)
        if table.ndim != 2 or table.shape[1] != 6:
            raise ValueError(f"{args.points} must be an N x 6 array (position, normal), "
                             f"got shape {table.shape}")
        points, normals = table[:, :3], table[:, 3:]
        lengths = np.linalg.norm(normals, axis=1)
        if np.any(lengths < 1e-6) or not np.all(np.isfinite(table)):
            raise ValueError(f"{args.points} has zero normals or non-finite values")
        normals = normals / lengths[:, None]
    else:
        samples = sample_surface(scene.mesh, args.spacing, seed=args.seed)
        points, normals = samples.positions, samples.normals
    engine = PredictionEngine(scene.mesh)
    result = engine.predict(args.predictor, points, normals, views, args.max_range)
    out = {
        "predictor": args.predictor,
        "reconstructability": [float(v) for v in result.values],
        "visible_views": [int(v) for v in result.visible_views],
        "points": np.round(points, 4).tolist(),
        "normals": np.round(normals, 5).tolist(),
        "origin": list(scene.origin),
        "max_range": args.max_range,
        "compute_time_s": result.compute_time_s,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out), encoding="utf-8")
    seen = result.visible_views > 0
    print(f"{args.predictor}: {len(points)} points, {len(views)} views, "
          f"{seen.mean():.1%} seen, mean {result.values.mean():.3f}, "
          f"{result.compute_time_s:.2f} s -> {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recon", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    predict = commands.add_parser("predict", help="per-point reconstructability of a proxy "
                                                  "for a set of views")
    add_scene_arguments(predict)
    predict.add_argument("--views", required=True, type=Path, help="views file (VIEWS.json)")
    source = predict.add_mutually_exclusive_group()
    source.add_argument("--points", type=Path, default=None,
                        help="N x 6 .npy of positions and normals (default: sample the proxy)")
    source.add_argument("--spacing", type=float, default=2.0,
                        help="sample spacing on the proxy (m) when --points is not given")
    predict.add_argument("--seed", type=int, default=0, help="sampling seed")
    predict.add_argument("--predictor", default="smith", choices=sorted(PREDICTORS))
    predict.add_argument("--max-range", type=float, default=120.0,
                         help="views farther than this (m) do not see a point")
    predict.add_argument("--out", required=True, type=Path, help="output JSON")
    predict.set_defaults(run=cmd_predict)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (SceneLoadError, PredictionError, ValueError, OSError) as error:
        print(f"recon {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
