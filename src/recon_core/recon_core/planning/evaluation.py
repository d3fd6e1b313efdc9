"""Incremental evaluation of predicted reconstructability while a planner edits its views.

An optimiser tries thousands of small edits (add, remove or move one view). Recomputing the
visibility and the prediction of every sample point for each try would cost a full
prediction per try. Instead :class:`IncrementalEvaluator` keeps

* per view, the sample points it sees (its visibility, computed once per pose), and
* per point, its current predicted reconstructability,

and an edit re-predicts only the points the edited views saw or now see. It goes through the
predictor registry's interface, ``predict(points, normals, views, visibility)``, on the
affected points only, so it works for every registered predictor; the views passed are just
those that see an affected point. That is exact for any predictor whose value at a point
depends only on the views that see it (the heuristics and the learned predictor of the paper,
section 4, whose per-point encoder sees only the point's visible views).

A predictor whose value is a sum over each pair of a point's views (Smith's, which has
``pair_terms``) is not run again for an edit of a few views: the affected points' values
change by the edited views' pairs alone, 2K pair terms for a move at K views per point
instead of K(K-1)/2 (10x faster at K = 31: README, "Benchmarks").

Not cached: the learned network's per-(point, view) features and view-MLP outputs. Together
they are 9-10 % of its time per point (1,024 points x 30 views on the 2-core AMD EPYC machine:
features 9 ms and MLP 13 ms of 236 ms in bf16, 10 and 53 of 644 in fp32; README,
"Benchmarks"), so a cache could make an edit at most 1.1x faster, at 512 bytes per pair in
bf16 (0.34 GB for the 300 m Den Haag block's 21,849 points at 30 views each). The two
attention encoders, which see every view of a point, are the rest and change with any edit
of its views.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from recon_core.geometry.camera import CameraModel, ViewSet
from recon_core.geometry.visibility import (
    PointGrid,
    RayCaster,
    Visibility,
    VisibilityConfig,
    compute_visibility,
)
from recon_core.prediction.predictors import Predictor


@dataclass
class Pose:
    """A candidate viewpoint: position (3,) and optical-to-map rotation (3, 3)."""

    position: np.ndarray
    rotation: np.ndarray


@dataclass
class Edit:
    """The outcome of a tried edit, before it is applied: the affected points and their
    predicted values after the edit."""

    removed: tuple[int, ...]
    added: tuple[Pose, ...]
    added_seen: tuple[np.ndarray, ...]
    points: np.ndarray
    """Indices of the affected sample points."""
    values: np.ndarray
    """Their predicted reconstructability after the edit."""


PREDICT_CHUNK_POINTS = 1024
"""Points predicted between two ``check`` calls of a large edit: at most about 0.75 s of the
learned predictor on the 2-core build machine (1,358-6,070 points/s on planners' requests,
README "Learned predictor")."""
CHECK_EVERY_VIEWS = 16
"""New views whose visibility is computed between two ``check`` calls."""
PAIR_UPDATE_MAX_VIEWS = 4
"""Edits of at most this many views update a pair-sum predictor (Smith's) by their pairs;
larger ones (a dense start, a batch removal) predict their points again."""


class IncrementalEvaluator:
    """The views of a plan under construction, each with its cached visibility, and the
    per-point predicted reconstructability they give. Views are addressed by a slot id that
    stays valid until the view is removed."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, camera: CameraModel,
                 caster: RayCaster, predictor: Predictor,
                 visibility: VisibilityConfig | None = None,
                 check: Callable[[], None] | None = None):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        self.camera = camera
        self.caster = caster
        self.predictor = predictor
        self.visibility_config = visibility or VisibilityConfig()
        self.grid = PointGrid.build(self.points, self.visibility_config.cull_cell_m)
        """The points' culling grid, built once for every visibility query."""
        self.check = check or (lambda: None)
        """Called between the parts of a large edit (every CHECK_EVERY_VIEWS new views and
        PREDICT_CHUNK_POINTS predicted points); raises to abandon the edit, so a cancel is
        heard within about a second also in one large step (zhou2020's dense start)."""
        self.values = np.zeros(len(self.points))
        self.points_predicted = 0
        """Point predictions made so far (the work counter the benchmark divides by)."""
        self._positions: list[np.ndarray] = []
        self._rotations: list[np.ndarray] = []
        self._seen: list[np.ndarray | None] = []
        self._pairs: tuple[np.ndarray, np.ndarray] | None = None
        self._views_per_point: np.ndarray | None = None

    # --- the views ---------------------------------------------------------------------------

    @property
    def slots(self) -> list[int]:
        """Slot ids of the current views, in insertion order."""
        return [slot for slot, seen in enumerate(self._seen) if seen is not None]

    def __len__(self) -> int:
        return sum(seen is not None for seen in self._seen)

    def pose(self, slot: int) -> Pose:
        return Pose(self._positions[slot], self._rotations[slot])

    def seen_by(self, slot: int) -> np.ndarray:
        """Indices of the sample points the view in ``slot`` sees."""
        seen = self._seen[slot]
        if seen is None:
            raise KeyError(f"no view in slot {slot}")
        return seen

    def view_set(self, slots: list[int] | None = None) -> ViewSet:
        slots = self.slots if slots is None else slots
        if not slots:
            return ViewSet(np.zeros((0, 3)), np.zeros((0, 3, 3)), self.camera)
        return ViewSet(np.array([self._positions[s] for s in slots]),
                       np.array([self._rotations[s] for s in slots]), self.camera)

    def visible_points(self, pose: Pose) -> np.ndarray:
        """Sample points a pose would see (image, range, facing and occlusion tests)."""
        single = ViewSet(pose.position[None], pose.rotation[None], self.camera)
        visibility = compute_visibility(self.points, self.normals, single, self.caster,
                                        self.visibility_config, self.grid)
        return np.nonzero(visibility.counts())[0]

    def views_per_point(self) -> np.ndarray:
        """How many current views see each sample point."""
        if self._views_per_point is None:
            self._views_per_point = np.bincount(self.pairs()[0], minlength=len(self.points))
        return self._views_per_point

    def values_after(self, points: np.ndarray, remove: tuple[int, ...] = (),
                     add: tuple[Pose, ...] = (), add_seen: tuple[np.ndarray, ...] = ()) -> np.ndarray:
        """Predicted values of ``points`` (sorted indices) after an edit whose added views see
        ``add_seen``, changing nothing: a part of what ``try_edit`` predicts, for a search
        that scores a sample of the affected points."""
        return self._predict(np.asarray(points, dtype=np.int64), tuple(remove), tuple(add),
                             tuple(add_seen))

    def views_seeing(self, point_mask: np.ndarray) -> np.ndarray:
        """Slots of the views that see at least one point of a boolean point mask."""
        point, slot = self.pairs()
        return np.unique(slot[point_mask[point]])

    # --- edits -------------------------------------------------------------------------------

    def try_edit(self, remove: tuple[int, ...] = (), add: tuple[Pose, ...] = (),
                 add_seen: tuple[np.ndarray, ...] | None = None) -> Edit:
        """Predict the affected points after removing and adding views, changing nothing."""
        if add_seen is None:
            seen = []
            for k, pose in enumerate(add):
                if k % CHECK_EVERY_VIEWS == CHECK_EVERY_VIEWS - 1:
                    self.check()
                seen.append(self.visible_points(pose))
            add_seen = tuple(seen)
        parts = [self.seen_by(slot) for slot in remove] + list(add_seen)
        affected = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
        values = self._predict(affected, tuple(remove), tuple(add), tuple(add_seen))
        return Edit(tuple(remove), tuple(add), tuple(add_seen), affected, values)

    def apply(self, edit: Edit) -> list[int]:
        """Make a tried edit current; returns the slots of the added views."""
        for slot in edit.removed:
            self._seen[slot] = None
        added = []
        for pose, seen in zip(edit.added, edit.added_seen):
            self._positions.append(np.asarray(pose.position, dtype=float))
            self._rotations.append(np.asarray(pose.rotation, dtype=float))
            self._seen.append(np.asarray(seen, dtype=np.int64))
            added.append(len(self._seen) - 1)
        self.values[edit.points] = edit.values
        self._pairs = self._views_per_point = None
        return added

    def add(self, poses: list[Pose]) -> list[int]:
        """Add views at once (one prediction of everything they affect); returns their slots."""
        if not poses:
            return []
        return self.apply(self.try_edit(add=tuple(poses)))

    def remove(self, slots: list[int]) -> None:
        if slots:
            self.apply(self.try_edit(remove=tuple(slots)))

    def move(self, slot: int, pose: Pose) -> int:
        """Replace one view by another pose; returns the new slot."""
        return self.apply(self.try_edit(remove=(slot,), add=(pose,)))[0]

    def snapshot(self) -> tuple:
        """The current views and values, for :meth:`restore` (cheap: arrays are shared)."""
        return (list(self._positions), list(self._rotations), list(self._seen),
                self.values.copy())

    def restore(self, snapshot: tuple) -> None:
        """Back to a :meth:`snapshot` (slots taken since then are freed)."""
        positions, rotations, seen, values = snapshot
        self._positions, self._rotations, self._seen = list(positions), list(rotations), list(seen)
        self.values = values.copy()
        self._pairs = self._views_per_point = None

    def from_scratch(self) -> np.ndarray:
        """Every point predicted again from a full visibility computation of the current views
        (what the incremental values must equal; the benchmark's baseline)."""
        views = self.view_set()
        if len(views) == 0:
            return np.zeros(len(self.points))
        visibility = compute_visibility(self.points, self.normals, views, self.caster,
                                        self.visibility_config, self.grid)
        self.points_predicted += len(self.points)
        return self._unseen_zero(self.predictor.predict(self.points, self.normals, views, visibility),
                                 visibility)

    @staticmethod
    def _unseen_zero(values, visibility: Visibility) -> np.ndarray:
        """A point no view of the plan sees is not reconstructed, whatever a network's output
        for zero views is (weights without NetworkConfig.min_views give about 0.002): 0,
        incrementally and from scratch alike."""
        values = np.asarray(values, dtype=np.float64).copy()
        values[visibility.counts() == 0] = 0.0
        return values

    # --- internals ---------------------------------------------------------------------------

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """(point, slot) of every current point-view visibility pair (rebuilt after an edit)."""
        if self._pairs is None:
            slots = self.slots
            if slots:
                seen = [self._seen[s] for s in slots]
                self._pairs = (np.concatenate(seen),
                               np.repeat(np.asarray(slots, dtype=np.int64),
                                         [len(s) for s in seen]))
            else:
                self._pairs = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        return self._pairs

    def _predict(self, affected: np.ndarray, removed: tuple[int, ...], added: tuple[Pose, ...],
                 added_seen: tuple[np.ndarray, ...]) -> np.ndarray:
        """The predictor on the affected points, with the views that see them after the edit
        (in parts of PREDICT_CHUNK_POINTS points, ``check`` between them: each point's value
        depends on its own views only)."""
        if len(affected) == 0:
            return np.zeros(0)
        if len(affected) > PREDICT_CHUNK_POINTS:
            parts = []
            for start in range(0, len(affected), PREDICT_CHUNK_POINTS):
                self.check()
                parts.append(self._predict(affected[start:start + PREDICT_CHUNK_POINTS], removed,
                                           added, added_seen))
            return np.concatenate(parts)
        pair_terms = getattr(self.predictor, "pair_terms", None)
        if pair_terms is not None and len(removed) + len(added) <= PAIR_UPDATE_MAX_VIEWS:
            self.points_predicted += len(affected)
            return self._pair_update(affected, removed, added, added_seen, pair_terms)
        mask = np.zeros(len(self.points), dtype=bool)
        mask[affected] = True
        point, slot = self.pairs()
        keep = mask[point]
        if removed:
            keep &= ~np.isin(slot, removed)
        pair_point, pair_slot = [point[keep]], [slot[keep]]
        new_slot = len(self._seen)
        for offset, seen in enumerate(added_seen):  # new views get slots past the current ones
            seen = np.asarray(seen, dtype=np.int64)
            seen = seen[mask[seen]]  # values_after may ask for some of the points only
            pair_point.append(seen)
            pair_slot.append(np.full(len(seen), new_slot + offset, dtype=np.int64))
        pair_point, pair_slot = np.concatenate(pair_point), np.concatenate(pair_slot)
        if len(pair_point) == 0:  # nothing sees them any more
            return np.zeros(len(affected))
        used, local_view = np.unique(pair_slot, return_inverse=True)
        positions = np.array([self._positions[s] if s < new_slot else added[s - new_slot].position
                              for s in used]).reshape(-1, 3)
        rotations = np.array([self._rotations[s] if s < new_slot else added[s - new_slot].rotation
                              for s in used]).reshape(-1, 3, 3)
        views = ViewSet(positions, rotations, self.camera)
        local_point = np.searchsorted(affected, pair_point)
        visibility = Visibility.from_pairs(local_point, local_view.ravel(), len(affected),
                                           len(views))
        self.points_predicted += len(affected)
        return self._unseen_zero(self.predictor.predict(self.points[affected], self.normals[affected],
                                                        views, visibility), visibility)

    def _pair_update(self, affected: np.ndarray, removed: tuple[int, ...], added: tuple[Pose, ...],
                     added_seen: tuple[np.ndarray, ...], pair_terms) -> np.ndarray:
        """The values of a predictor that sums a term over each pair of a point's views
        (Smith's): the current value less the pairs of the removed views, plus those of the
        added ones. A move at K views per point computes 2K pair terms instead of K(K-1)/2."""
        mask = np.zeros(len(self.points), dtype=bool)
        mask[affected] = True
        local = np.full(len(self.points), -1, dtype=np.int64)
        local[affected] = np.arange(len(affected))
        point, slot = self.pairs()
        near = mask[point]
        point, slot = point[near], slot[near]
        kept = ~np.isin(slot, removed) if removed else np.ones(len(point), dtype=bool)
        kept_point, kept_slot = point[kept], slot[kept]
        used, inverse = np.unique(kept_slot, return_inverse=True)
        kept_positions = np.array([self._positions[s] for s in used]).reshape(-1, 3)[inverse.ravel()]
        edited = [(self._positions[r], self._seen[r][mask[self._seen[r]]], -1.0) for r in removed]
        edited += [(np.asarray(pose.position, dtype=float),
                    np.asarray(seen, dtype=np.int64)[mask[np.asarray(seen, dtype=np.int64)]], 1.0)
                   for pose, seen in zip(added, added_seen)]
        values = self.values[affected].copy()
        views_after = np.bincount(local[kept_point], minlength=len(affected))

        def add_terms(pair_point: np.ndarray, first: np.ndarray, second: np.ndarray, sign: float):
            if len(pair_point):
                terms = pair_terms(self.points[pair_point], self.normals[pair_point], first, second)
                values[:] += sign * np.bincount(local[pair_point], weights=terms,
                                                minlength=len(affected))

        for k, (position, seen, sign) in enumerate(edited):
            sees = np.zeros(len(self.points), dtype=bool)
            sees[seen] = True
            with_kept = sees[kept_point]
            add_terms(kept_point[with_kept], kept_positions[with_kept],
                      np.broadcast_to(position, (int(with_kept.sum()), 3)), sign)
            for other_position, other_seen, other_sign in edited[k + 1:]:
                if other_sign == sign:  # pairs among the removed (or the added) views, once
                    both = np.intersect1d(seen, other_seen, assume_unique=True)
                    add_terms(both, np.broadcast_to(position, (len(both), 3)),
                              np.broadcast_to(other_position, (len(both), 3)), sign)
            if sign > 0:
                views_after += np.bincount(local[seen], minlength=len(affected))
        values[views_after < 2] = 0.0  # no pair left: exactly 0, as from scratch
        return np.maximum(values, 0.0)
