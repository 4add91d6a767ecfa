"""What the camera has seen on the ground, kept in the odom frame until the boom passes over it.

The camera looks ahead of the boom, so a weed seen now is sprayed a second or more later, when a
nozzle is over it. Each accepted frame adds, in the odom frame (REP-105: continuous): the ground
footprint the frame saw (so that only looked-at ground is ever sprayed) and its detections'
footprints; a malformed frame adds only its rice (:meth:`GroundMap.add_vetoes`).

Forgetting (:meth:`GroundMap.prune`): frames and weeds older than ``memory_s`` are dropped. Rice is
kept while it is younger than ``memory_s`` OR any kept frame still covers it: rice seen once and
then missed by later frames (flicker, a stopped tractor) keeps vetoing for as long as that ground
counts as observed. Anything stamped after ``now`` (a clock that went backwards) is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agrinav.config import check

from . import geometry
from .discrimination import RICE, GroundDetections


@dataclass
class GroundMapParams:
    """Memory of observed ground and detections."""

    memory_s: float = 10.0  # s; frames and weeds older than this are forgotten (rice: see GroundMap.prune)

    def validate(self) -> None:
        check(self.memory_s > 0, "memory_s", "must be > 0 s")


class GroundMap:
    """Observed-ground footprints and detections in the odom frame, with their image stamps."""

    def __init__(self, params: GroundMapParams | None = None):
        self.params = params or GroundMapParams()
        self.params.validate()
        self.frames = np.zeros((0, 4, 2))
        self.frame_t = np.zeros(0)
        self.det = GroundDetections.empty()
        self.det_t = np.zeros(0)

    def _add_detections(self, stamp: float, pose, detections: GroundDetections) -> None:
        if not len(detections):
            return
        x, y, yaw = pose
        fp = geometry.transform(detections.footprints, x, y, yaw)
        self.det = GroundDetections(np.concatenate([self.det.footprints, fp]),
                                    np.concatenate([self.det.labels, detections.labels]),
                                    np.concatenate([self.det.scores, detections.scores]))
        self.det_t = np.concatenate([self.det_t, np.full(len(detections), stamp)])

    def add_frame(self, stamp: float, pose: tuple[float, float, float], view: np.ndarray,
                  detections: GroundDetections) -> None:
        """Add one frame: ``view`` (4, 2) and detection footprints in base_link at ``pose`` (x, y, yaw)."""
        x, y, yaw = pose
        self.frames = np.concatenate([self.frames, geometry.transform(np.asarray(view).reshape(1, 4, 2), x, y, yaw)])
        self.frame_t = np.append(self.frame_t, stamp)
        self._add_detections(stamp, pose, detections)

    def add_vetoes(self, stamp: float, pose: tuple[float, float, float], rice_footprints: np.ndarray) -> None:
        """Add rice footprints (base_link at ``pose``) without observed ground or weeds (a malformed frame)."""
        fp = np.asarray(rice_footprints, dtype=np.float64).reshape(-1, 4, 2)
        fp = fp[np.isfinite(fp).all(axis=(1, 2))]
        self._add_detections(stamp, pose, GroundDetections(fp, np.full(len(fp), RICE, np.int64), np.ones(len(fp))))

    def prune(self, now: float, future_s: float = 1e-9) -> None:
        """Forget old frames and weeds; keep rice while young or covered by a kept frame; drop what is
        stamped more than ``future_s`` after ``now`` (the boom's clock-skew tolerance)."""
        keep_f = (self.frame_t >= now - self.params.memory_s) & (self.frame_t <= now + future_s)
        self.frames, self.frame_t = self.frames[keep_f], self.frame_t[keep_f]
        young = (self.det_t >= now - self.params.memory_s) & (self.det_t <= now + future_s)
        old_rice = ~young & (self.det.labels == RICE) & (self.det_t <= now + future_s)
        if old_rice.any() and len(self.frames):
            covered = geometry.overlaps(self.det.footprints[old_rice], self.frames).any(axis=1)
            keep_old = np.zeros(len(self.det_t), bool)
            keep_old[np.flatnonzero(old_rice)[covered]] = True
            young |= keep_old
        self.det = GroundDetections(self.det.footprints[young], self.det.labels[young], self.det.scores[young])
        self.det_t = self.det_t[young]

    def clear(self) -> None:
        self.__init__(self.params)
