"""One registry of reconstructability predictors, and the engine that serves them on a proxy.

A new predictor is one decorated class: ``@register_predictor("name", "what it is")`` whose
constructor takes PredictorOptions and which has a
``predict(points, normals, views, visibility) -> values`` method.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import trimesh

from recon_core.errors import PredictionError, PredictionErrorCode
from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.sampling import SamplePoints
from recon_core.geometry.visibility import RayCaster, Visibility, VisibilityConfig, compute_visibility
from recon_core.prediction.heuristics import (
    SmithConfig,
    smith_pair_terms,
    smith_reconstructability,
    visible_view_count,
)
from recon_core.prediction.models import SHIPPED_IMAGE_WEIGHTS, SHIPPED_WEIGHTS


class Predictor(Protocol):
    def predict(self, points: np.ndarray, normals: np.ndarray, views: ViewSet,
                visibility: Visibility) -> np.ndarray: ...


@dataclass(frozen=True)
class PredictorOptions:
    """How a predictor runs; the heuristics ignore all of it."""

    weights: str = ""
    """Weights file of the learned predictors; empty = the shipped model
    (recon_core/prediction/models/learned.pt)."""
    device: str = "auto"
    """torch device: "cpu", "cuda", or "auto" (the GPU when there is one)."""
    batch_size: int = 2048
    """Points evaluated per chunk: bounds memory (features + activations) per request."""
    threads: int = 0
    """torch CPU threads; 0 = torch's default."""
    precision: str = "auto"
    """"fp32", "bf16" weights (about 2x faster on CPUs with AMX or AVX512-BF16; Spearman with
    fp32 >= 0.995, tested), or "auto": bf16 on a GPU or such a CPU, else fp32. learned_images
    runs fp32."""
    target: str = "completeness"
    """Which output `learned` serves: "completeness" (phase 2, aware of proxy error) or
    "accuracy" (phase 1)."""
    image_weights: str = ""
    """Weights file of `learned_images`; empty = the shipped model
    (recon_core/prediction/models/learned_images.pt)."""

    def __post_init__(self):
        """Refused where they are set (a node's parameters, the CLI's flags), not later by
        every request."""
        if self.target not in SERVED_TARGETS:
            raise ValueError(f"target must be one of {SERVED_TARGETS}, got {self.target!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if not (isinstance(self.batch_size, int) and self.batch_size >= 1):
            raise ValueError(f"batch_size must be an integer >= 1, got {self.batch_size!r}")
        kind, colon, index = str(self.device).partition(":")
        if self.device not in ("auto", "cpu", "cuda") and not (kind == "cuda" and colon and index.isdigit()):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}")
        if not (isinstance(self.threads, int) and self.threads >= 0):
            raise ValueError(f"threads must be an integer >= 0 (0 = torch's default), got "
                             f"{self.threads!r}")


SERVED_TARGETS = ("completeness", "accuracy")
"""The spatial network's outputs (prediction.learned.TARGETS, which imports torch)."""


PREDICTOR_OPTION_PARAMETERS = {
    "batch_size": "points per inference batch",
    "device": "torch device (auto, cpu, cuda)",
    "image_weights": "learned_images weights file; empty = the shipped model",
    "precision": "fp32, bf16 or auto",
    "target": "the learned output served (completeness or accuracy)",
    "threads": "torch CPU threads; 0 = default",
    "weights": "learned weights file; empty = the shipped model",
}
"""The ROS parameters (name: description) that set :class:`PredictorOptions` in every node
that predicts (recon_predictor, and view_planner, which predicts in-process), so that both
load the same weights the same way."""


def options_from_parameters(get: Callable[[str, object], object]) -> PredictorOptions:
    """PredictorOptions from ``get(name, default)``, a node's parameter lookup, over the
    names of PREDICTOR_OPTION_PARAMETERS."""
    defaults = PredictorOptions()
    return PredictorOptions(**{name: get(name, getattr(defaults, name))
                               for name in PREDICTOR_OPTION_PARAMETERS})


@dataclass(frozen=True)
class PredictorEntry:
    name: str
    description: str
    factory: Callable[[PredictorOptions], Predictor]


PREDICTORS: dict[str, PredictorEntry] = {}


def register_predictor(name: str, description: str):
    def decorate(cls):
        if name in PREDICTORS:
            raise ValueError(f"predictor {name!r} registered twice")
        PREDICTORS[name] = PredictorEntry(name, description, cls)
        return cls
    return decorate


def make_predictor(name: str, options: PredictorOptions | None = None) -> Predictor:
    if name not in PREDICTORS:
        raise PredictionError(PredictionErrorCode.UNKNOWN_PREDICTOR,
                              f"unknown predictor {name!r}; available: {sorted(PREDICTORS)}")
    return PREDICTORS[name].factory(options or PredictorOptions())


def default_predictor() -> str:
    """`learned` once trained weights ship with the package, `smith` until then."""
    return "learned" if SHIPPED_WEIGHTS.is_file() else "smith"


@register_predictor("smith", "Smith et al. 2018 pairwise heuristic (sum over view pairs)")
class SmithPredictor:
    views_only_raise = True
    """A view added never lowers a point's value (a sum of non-negative pair terms); the
    planners' elimination relies on it where it holds (planning/optimise.py)."""

    def __init__(self, options: PredictorOptions | None = None, config: SmithConfig | None = None):
        self.config = config or SmithConfig()

    def predict(self, points, normals, views, visibility):
        return smith_reconstructability(points, normals, views.positions, visibility, self.config)

    def pair_terms(self, points, normals, positions_a, positions_b) -> np.ndarray:
        """Each pair's share of a point's value, which is the sum over its pairs of views:
        the incremental evaluator updates a point by the edited views' pairs alone."""
        return smith_pair_terms(points, normals, positions_a, positions_b, self.config)


@register_predictor("visible_count", "number of views that see the point")
class VisibleCountPredictor:
    views_only_raise = True
    """A view added never lowers a count."""

    def __init__(self, options: PredictorOptions | None = None):
        pass

    def predict(self, points, normals, views, visibility):
        return visible_view_count(visibility)


@register_predictor("learned", "the paper's spatial network (Liu et al. 2022), no images")
class LearnedPredictor:
    """Loads its weights once; torch is imported only when this predictor is made."""

    def __init__(self, options: PredictorOptions | None = None):
        import torch

        from recon_core.prediction import learned

        options = options or PredictorOptions()
        try:
            self.device = learned.resolve_device(options.device)
            model = learned.load_weights(Path(options.weights or SHIPPED_WEIGHTS),
                                         self.device)
            self.net = learned.cast_for_precision(
                model.net, learned.resolve_precision(options.precision, self.device))
        except (learned.LearnedModelError, ValueError) as error:
            raise PredictionError(PredictionErrorCode.MODEL_UNAVAILABLE,
                                  f"learned predictor: {error}") from None
        self._threads = _TorchThreads(torch, options.threads)
        self.batch_size = options.batch_size
        self.output = learned.TARGETS.index(options.target)
        self.scale = model.scales[options.target]
        self.training = model.training
        self.trained_max_range = model.training.get("max_range_m")
        """Visibility range (m) of the dataset it was trained on (None: not recorded)."""
        self._learned = learned

    def predict(self, points, normals, views, visibility):
        points = np.asarray(points, dtype=np.float64)
        normals = np.asarray(normals, dtype=np.float64)
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))
                and np.all(np.isfinite(views.positions)) and np.all(np.isfinite(views.rotations))):
            raise PredictionError(PredictionErrorCode.INVALID_REQUEST,
                                  "points, normals and views must be finite (NaN or inf given)")
        self._threads.apply()
        values = np.zeros(len(points))  # the floor of points with too few views
        answered = self._learned.answered_points(visibility, self.net.config.min_views)
        if len(answered) < len(points):
            points, normals, visibility = points[answered], normals[answered], visibility.rows(answered)
        if len(answered):
            outputs = self._learned.predict_points(self.net, points, normals, views, visibility,
                                                   self.batch_size, self.device)
            values[answered] = self.scale.decode(outputs[:, self.output])
        return values


class _TorchThreads:
    """torch's intra-op thread count (``threads``; 0 = torch's default), set in the thread
    that predicts: it is per thread, and a predictor is made in one thread (a loader) and
    used from others (an executor's)."""

    def __init__(self, torch, threads: int):
        self._torch, self.threads = torch, threads
        self.apply()

    def apply(self) -> None:
        if self.threads > 0 and self._torch.get_num_threads() != self.threads:
            self._torch.set_num_threads(self.threads)


MAX_FEATURE_MAP_BYTES = 2 * 2**30
"""Most memory the pre-flight images' feature maps may take (float32, a quarter of the image
size each side): 80 images at 640 x 480 take 0.2 GB, at 4000 x 3000 7.7 GB."""


@register_predictor("learned_images", "the paper's network with its image branch: completeness "
                                      "refined by the pre-flight images the server holds")
class LearnedImagesPredictor:
    """Completeness only, fp32. Each pre-flight image's feature map is computed once: a new
    set that starts with the images of the last one (in-flight photos appended to the
    pre-flight, as a re-plan joins them) computes maps for the appended images only."""

    uses_preflight = True
    """The engine passes its pre-flight images and proxy caster to predict()."""

    def __init__(self, options: PredictorOptions | None = None):
        import torch

        from recon_core.prediction import image_branch, learned

        options = options or PredictorOptions()
        if options.target != "completeness":
            raise PredictionError(PredictionErrorCode.MODEL_UNAVAILABLE,  # a server setting
                                  f"learned_images predicts completeness only, and this server's "
                                  f"target is {options.target!r} (recon_predictor: target)")
        try:
            self.device = learned.resolve_device(options.device)
            self.model = image_branch.load_image_weights(
                Path(options.image_weights or SHIPPED_IMAGE_WEIGHTS), self.device)
        except (learned.LearnedModelError, ValueError) as error:
            raise PredictionError(PredictionErrorCode.MODEL_UNAVAILABLE,
                                  f"learned_images: {error}") from None
        self._threads = _TorchThreads(torch, options.threads)
        self.batch_size = max(1, options.batch_size)
        self.trained_max_range = self.model.spatial.training.get("max_range_m")
        self._image_branch = image_branch
        self._bound, self._mapped, self._maps, self._tokens = (None, None), [], None, None
        self._lock = threading.Lock()  # one caller at a time: the maps and token cache are shared

    def predict(self, points, normals, views, visibility, preflight=None, caster=None):
        if preflight is None or caster is None:
            raise PredictionError(PredictionErrorCode.MODEL_UNAVAILABLE,
                                  "learned_images needs pre-flight images, and none were given "
                                  "(recon_predictor and view_planner: preflight_dir)")
        self._threads.apply()
        camera = preflight.views.camera
        held = self._image_branch.feature_map_bytes(len(preflight.images), camera.width, camera.height)
        if held > MAX_FEATURE_MAP_BYTES:
            raise PredictionError(PredictionErrorCode.TOO_LARGE,
                                  f"the feature maps of {len(preflight.images)} pre-flight images of "
                                  f"{camera.width} x {camera.height} would take {held / 2**30:.1f} GiB "
                                  f"(limit {MAX_FEATURE_MAP_BYTES / 2**30:.0f} GiB): give fewer or "
                                  "smaller images (the network was trained at 640 x 480)")
        with self._lock:
            if self._bound[0] is not preflight or self._bound[1] is not caster:  # new images or proxy
                self._maps = self._feature_maps(preflight.images)
                self._tokens = self._image_branch.TokenCache()  # a point's tokens depend on the set
                self._bound = (preflight, caster)
            return self._image_branch.predict_with_images(
                self.model, np.asarray(points, np.float64), np.asarray(normals, np.float64), views,
                visibility, preflight.views, self._maps, caster, self.batch_size, self.device,
                self._tokens)

    def _feature_maps(self, images):
        """Maps of ``images``, reusing those of the run of the same image objects that the
        last set started with."""
        import torch

        kept = 0
        while kept < min(len(images), len(self._mapped)) and images[kept] is self._mapped[kept]:
            kept += 1
        self._mapped = list(images)
        if kept and kept == len(images):
            return self._maps[:kept]
        fresh = self._image_branch.feature_maps(self.model.features, images[kept:])
        return torch.cat([self._maps[:kept], fresh]) if kept else fresh


class PreflightBound:
    """A predictor that takes pre-flight images, bound to them and to the proxy's ray caster,
    so it has the registry's plain predict() (what the planners' incremental evaluator calls)."""

    def __init__(self, predictor, preflight, caster):
        self.predictor, self.preflight, self.caster = predictor, preflight, caster

    def predict(self, points, normals, views, visibility):
        return self.predictor.predict(points, normals, views, visibility,
                                      preflight=self.preflight, caster=self.caster)


def bind_preflight(predictor: Predictor, preflight, caster) -> Predictor:
    """``predictor`` itself, or bound to the pre-flight images where it takes them."""
    if getattr(predictor, "uses_preflight", False):
        return PreflightBound(predictor, preflight, caster)
    return predictor


IMAGE_PREDICTORS = {"learned": "learned_images", "learned_images": "learned_images"}
"""What a request with use_images asks for, by the predictor it names."""


@dataclass
class RequestLimits:
    """Bounds on one prediction request, so a client cannot exhaust the server."""

    max_points: int = 200_000
    """Most sample points in one request."""
    max_views: int = 5_000
    """Most viewpoints in one request."""
    max_point_views: int = 200_000_000
    """Most point x view candidates (the visibility test's work)."""
    max_range_limit: float = 1_000.0
    """Largest max_range a request may ask for (metres)."""


@dataclass
class PredictionResult:
    points: np.ndarray
    normals: np.ndarray
    values: np.ndarray
    visible_views: np.ndarray
    compute_time_s: float
    predictor: str = ""
    """The predictor that answered (use_images turns `learned` into `learned_images`)."""
    note: str = ""
    """A caveat about the answer, said with it (e.g. views farther than the network saw)."""


def _as_array(name: str, flat, width: int) -> np.ndarray:
    array = np.asarray(flat, dtype=np.float64).ravel()
    if len(array) % width:
        raise PredictionError(PredictionErrorCode.INVALID_REQUEST,
                              f"{name} has {len(array)} values, not a multiple of {width}")
    if not np.all(np.isfinite(array)):
        raise PredictionError(PredictionErrorCode.INVALID_REQUEST, f"{name} contains NaN or inf")
    return array.reshape(-1, width)


def parse_request(points_flat, normals_flat, view_positions_flat, view_orientations_flat,
                  camera: dict, max_range: float, limits: RequestLimits
                  ) -> tuple[np.ndarray | None, np.ndarray | None, ViewSet, float | None]:
    """Validate flat request arrays; raise PredictionError with the code to answer.

    Returns points and normals (None when both are empty: use the proxy samples), the views,
    and max_range (None for the server default).
    """
    invalid = PredictionErrorCode.INVALID_REQUEST
    points = _as_array("points", points_flat, 3)
    normals = _as_array("normals", normals_flat, 3)
    if len(points) != len(normals):
        raise PredictionError(invalid, f"{len(points)} points but {len(normals)} normals")
    if len(points) > limits.max_points:
        raise PredictionError(PredictionErrorCode.TOO_LARGE,
                              f"{len(points)} points, over the limit of {limits.max_points}")
    if len(points):
        lengths = np.linalg.norm(normals, axis=1)
        if np.any(lengths < 1e-6):
            raise PredictionError(invalid, f"{int(np.sum(lengths < 1e-6))} normals are zero")
        normals = normals / lengths[:, None]
    positions = _as_array("view_positions", view_positions_flat, 3)
    quats = _as_array("view_orientations", view_orientations_flat, 4)
    if len(positions) == 0:
        raise PredictionError(invalid, "no views given")
    if len(positions) != len(quats):
        raise PredictionError(invalid, f"{len(positions)} view positions but {len(quats)} "
                                       "orientations")
    if len(positions) > limits.max_views:
        raise PredictionError(PredictionErrorCode.TOO_LARGE,
                              f"{len(positions)} views, over the limit of {limits.max_views}")
    try:
        camera_model = CameraModel.from_dict(camera)
        views = ViewSet.from_quaternions(positions, quats, camera_model)
    except ValueError as error:
        raise PredictionError(invalid, str(error)) from None
    if not math.isfinite(max_range) or max_range < 0:
        raise PredictionError(invalid, f"max_range must be finite and >= 0, got {max_range}")
    if max_range > limits.max_range_limit:
        raise PredictionError(invalid, f"max_range {max_range} m over the limit of "
                                       f"{limits.max_range_limit} m")
    if not len(points):
        return None, None, views, (max_range or None)
    return points, normals, views, (max_range or None)


class PredictionEngine:
    """A proxy (for occlusion and default samples) plus the registered predictors."""

    def __init__(self, mesh: trimesh.Trimesh | None = None, samples: SamplePoints | None = None,
                 visibility: VisibilityConfig | None = None, limits: RequestLimits | None = None,
                 options: PredictorOptions | None = None):
        self.visibility_config = visibility or VisibilityConfig()
        self.limits = limits or RequestLimits()
        self.options = options or PredictorOptions()
        self._predictors: dict[str, Predictor] = {}
        self.mesh = None
        self.caster = None
        self.samples = None
        self.preflight = None
        self.proxy_refused: str | None = None
        """Why the last proxy offered was unusable (None: it was used, or none came yet)."""
        if mesh is not None:
            self.set_proxy(mesh, samples)

    def set_proxy(self, mesh: trimesh.Trimesh, samples: SamplePoints | None) -> None:
        self.caster = RayCaster(mesh)
        self.mesh = mesh
        self.samples = samples
        self.proxy_refused = None

    def refuse_proxy(self, reason: str) -> None:
        """Drop the proxy held: a newer one came and was unusable, so answering on the old
        one would predict for a stale scene. Requests get NO_PROXY with ``reason``."""
        self.mesh = self.caster = self.samples = None
        self.proxy_refused = reason

    def set_preflight(self, preflight) -> None:
        """Pre-flight images (image_branch.PreflightImages) for `learned_images`, or None."""
        self.preflight = preflight

    def predictor(self, name: str) -> Predictor:
        if name not in self._predictors:
            self._predictors[name] = make_predictor(name, self.options)
        return self._predictors[name]

    def predict(self, predictor: str, points: np.ndarray | None, normals: np.ndarray | None,
                views: ViewSet, max_range: float | None = None,
                use_images: bool = False) -> PredictionResult:
        """``use_images``: refine with the pre-flight images (`learned` becomes
        `learned_images`; a heuristic takes none)."""
        start = time.perf_counter()
        if use_images:
            if predictor not in IMAGE_PREDICTORS:
                raise PredictionError(PredictionErrorCode.INVALID_REQUEST,
                                      f"use_images: {predictor!r} takes no images; use one of "
                                      f"{sorted(IMAGE_PREDICTORS)}")
            if self.preflight is None:
                raise PredictionError(PredictionErrorCode.MODEL_UNAVAILABLE,
                                      "use_images: this server holds no pre-flight images "
                                      "(recon_predictor: preflight_dir); send use_images=false")
            predictor = IMAGE_PREDICTORS[predictor]
        model = self.predictor(predictor)
        if self.caster is None:
            raise PredictionError(PredictionErrorCode.NO_PROXY,
                                  f"the last proxy was refused: {self.proxy_refused}"
                                  if self.proxy_refused else
                                  "no proxy loaded yet (waiting for /proxy/mesh or proxy_path)")
        if points is None:
            if self.samples is None or len(self.samples) == 0:
                raise PredictionError(PredictionErrorCode.INVALID_REQUEST,
                                      "no points given and the proxy has no sample points")
            points, normals = self.samples.positions, self.samples.normals
        if len(points) * len(views) > self.limits.max_point_views:
            raise PredictionError(PredictionErrorCode.TOO_LARGE,
                                  f"{len(points)} points x {len(views)} views is over the limit "
                                  f"of {self.limits.max_point_views}")
        config = self.visibility_config
        if max_range is not None:
            config = dataclasses.replace(config, max_range=max_range)
        visibility = compute_visibility(points, normals, views, self.caster, config)
        values = bind_preflight(model, self.preflight, self.caster).predict(
            points, normals, views, visibility)
        values = np.asarray(values, dtype=np.float64)
        trained = getattr(model, "trained_max_range", None)
        note = ""
        if trained and config.max_range > trained:
            note = (f"max_range {config.max_range:g} m is beyond the {trained:g} m the network was "
                    "trained at: views farther than that are outside what it learned")
        return PredictionResult(points, normals, values, visibility.counts(),
                                time.perf_counter() - start, predictor, note)
