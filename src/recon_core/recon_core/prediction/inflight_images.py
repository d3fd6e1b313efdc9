"""Images taken in flight, paired with their poses, for the image-aware predictor when the
rest of a mission is re-planned (README, "In-flight re-planning").

A camera driver publishes each photo (sensor_msgs/Image) and the pose it was taken at
(geometry_msgs/PoseStamped) with the same stamp; the two arrive separately and in either
order. This buffer pairs them by stamp and holds at most ``max_images`` pairs (the oldest go
first), so that memory stays bounded over a long flight. The pairs join the pre-flight images
(same camera: an image of another size is refused), which is how the photos taken refine the
predictions of the image branch.
"""

from __future__ import annotations

import threading
from collections import Counter, OrderedDict

import numpy as np

from recon_core.geometry.camera import ViewSet

ENCODINGS = {"rgb8": 3, "bgr8": 3}


class InflightImages:
    """A bounded, thread-safe buffer of in-flight photos with their poses."""

    def __init__(self, max_images: int = 500, max_unpaired: int = 50):
        if max_images < 1 or max_unpaired < 1:
            raise ValueError("max_images and max_unpaired must be >= 1")
        self.max_images = max_images
        self.max_unpaired = max_unpaired
        self._lock = threading.Lock()
        self._pairs: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._images: OrderedDict[int, np.ndarray] = OrderedDict()
        self._poses: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.skipped: Counter = Counter()
        """Why messages were dropped: unsupported encoding, malformed, bad pose, no partner."""

    def __len__(self) -> int:
        with self._lock:
            return len(self._pairs)

    def add_image(self, stamp_ns: int, data: bytes, width: int, height: int, encoding: str) -> None:
        channels = ENCODINGS.get(encoding)
        if channels is None:
            self.skipped["unsupported encoding"] += 1
            return
        if width <= 0 or height <= 0 or len(data) != width * height * channels:
            self.skipped["malformed image"] += 1
            return
        pixels = np.frombuffer(bytes(data), dtype=np.uint8).reshape(height, width, channels)
        rgb = np.ascontiguousarray(pixels if encoding == "rgb8" else pixels[..., ::-1])
        with self._lock:
            pose = self._poses.pop(stamp_ns, None)
            if pose is None:
                self._keep(self._images, stamp_ns, rgb)
            else:
                self._pair(stamp_ns, rgb, pose)

    def add_pose(self, stamp_ns: int, position: np.ndarray, rotation: np.ndarray) -> None:
        position, rotation = np.asarray(position, float), np.asarray(rotation, float)
        if position.shape != (3,) or rotation.shape != (3, 3) or not (
                np.isfinite(position).all() and np.isfinite(rotation).all()) \
                or abs(np.linalg.det(rotation) - 1.0) > 1e-3:
            self.skipped["malformed pose"] += 1
            return
        with self._lock:
            image = self._images.pop(stamp_ns, None)
            if image is None:
                self._keep(self._poses, stamp_ns, (position, rotation))
            else:
                self._pair(stamp_ns, image, (position, rotation))

    def _keep(self, waiting: OrderedDict, stamp_ns: int, item) -> None:
        waiting[stamp_ns] = item
        while len(waiting) > self.max_unpaired:
            waiting.popitem(last=False)
            self.skipped["no partner with the same stamp"] += 1

    def _pair(self, stamp_ns: int, rgb: np.ndarray, pose) -> None:
        self._pairs[stamp_ns] = (rgb, *pose)
        while len(self._pairs) > self.max_images:
            self._pairs.popitem(last=False)
            self.skipped["over max_images (oldest dropped)"] += 1

    def join(self, preflight):
        """``preflight`` (image_branch.PreflightImages) with the held pairs of its camera's
        size appended, as a new PreflightImages, and how many joined; ``preflight`` itself
        when none can (the image branch needs one camera for all its images)."""
        from recon_core.prediction.image_branch import PreflightImages  # imports torch

        if preflight is None:
            return None, 0
        camera = preflight.views.camera
        with self._lock:
            pairs = [self._pairs[stamp] for stamp in sorted(self._pairs)]
        kept = [pair for pair in pairs if pair[0].shape == (camera.height, camera.width, 3)]
        if not kept:
            return preflight, 0
        views = ViewSet(np.concatenate([preflight.views.positions, [p[1] for p in kept]]),
                        np.concatenate([preflight.views.rotations, [p[2] for p in kept]]), camera)
        return PreflightImages(views, list(preflight.images) + [p[0] for p in kept]), len(kept)
