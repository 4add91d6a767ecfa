"""What the camera has seen on the ground, kept in the world frame until the boom passes over it.

The camera looks ahead of the boom, so a weed seen now is sprayed a second or two later, when a nozzle
is over it. Each accepted frame adds, in the world (map) frame: the ground footprint the frame saw
(so that only looked-at ground is ever sprayed) and its detections' footprints. Entries older than
``memory_s`` are dropped: ground seen that long ago no longer counts as observed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agrinav.config import check

from . import geometry
from .discrimination import GroundDetections


@dataclass
class GroundMapParams:
    """Memory of observed ground and detections."""

    memory_s: float = 10.0  # s; frames (and their detections) older than this are forgotten

    def validate(self) -> None:
        check(self.memory_s > 0, "memory_s", "must be > 0 s")


class GroundMap:
    """Observed-ground footprints and detections in the world frame, with their image stamps."""

    def __init__(self, params: GroundMapParams | None = None):
        self.params = params or GroundMapParams()
        self.params.validate()
        self.frames = np.zeros((0, 4, 2))
        self.frame_t = np.zeros(0)
        self.det = GroundDetections.empty()
        self.det_t = np.zeros(0)

    def add_frame(self, stamp: float, pose: tuple[float, float, float], view: np.ndarray,
                  detections: GroundDetections) -> None:
        """Add one frame: ``view`` (4, 2) and detection footprints in base_link at ``pose`` (x, y, yaw)."""
        x, y, yaw = pose
        self.frames = np.concatenate([self.frames, geometry.transform(np.asarray(view).reshape(1, 4, 2), x, y, yaw)])
        self.frame_t = np.append(self.frame_t, stamp)
        if len(detections):
            fp = geometry.transform(detections.footprints, x, y, yaw)
            self.det = GroundDetections(np.concatenate([self.det.footprints, fp]),
                                        np.concatenate([self.det.labels, detections.labels]),
                                        np.concatenate([self.det.scores, detections.scores]))
            self.det_t = np.concatenate([self.det_t, np.full(len(detections), stamp)])

    def prune(self, now: float) -> None:
        """Forget frames and detections older than ``memory_s`` (and any from the future: a time jump)."""
        keep_f = (self.frame_t >= now - self.params.memory_s) & (self.frame_t <= now + 1.0)
        keep_d = (self.det_t >= now - self.params.memory_s) & (self.det_t <= now + 1.0)
        self.frames, self.frame_t = self.frames[keep_f], self.frame_t[keep_f]
        self.det = GroundDetections(self.det.footprints[keep_d], self.det.labels[keep_d], self.det.scores[keep_d])
        self.det_t = self.det_t[keep_d]

    def clear(self) -> None:
        self.__init__(self.params)
