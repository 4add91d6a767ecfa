"""The LiDAR-camera bridge's region of interest, applied on the ground to weed boxes only.

The spec's first bridge mechanism: the row detector "project[s] the detected row boundaries into the
camera's image plane and publish[es] them as a region-of-interest mask consumed by the camera-based
detector", which runs on :math:`I' = I \\odot M`, "reducing latency and suppressing background false
positives" (and "reduces detection inference region by an estimated 30 to 50 percent").

Built here as the half of that which works and cannot hurt the rice veto: a weed box counts only if its
ground footprint reaches into the corridor between the tracked row lines of ``/crop_row_state``, widened
by ``margin_m`` on each side. Rice boxes are never dropped, and no pixel is masked, because

* zeroed pixels cost a convolution as much as any others: the detector's input tensor, and so its
  compute, does not change (only a crop would save time);
* the rows bound the corridor, so a mask of the corridor cuts the rice hills at its edges in half and
  hides whatever lies beyond them: the veto must see every rice plant within its margin of the boom,
  and the boom (1.0 m) is wider than the corridor (0.76 m).

With the row lines :math:`n_k \\cdot p = d_k` in base_link at the image stamp (:math:`n = (-\\sin a,
\\cos a)`, left row ``k = L``, right ``k = R``, as in :mod:`agrinav.fusion.lidar_evidence`), the region is

.. math:: R = \\{p :\\ n_R \\cdot p \\ge d_R - m,\\ n_L \\cdot p \\le d_L + m,\\ x_0 \\le p_x \\le x_1\\}

with m = ``margin_m`` and :math:`[x_0, x_1]` the camera view's extent ahead of base_link: a convex
quadrilateral. A weed footprint F is kept when F and R overlap (:func:`agrinav.spray.geometry.overlaps`).
Without a usable corridor (rows lost or untracked, a row state too far from the image stamp, lines that
cross within the view) no weed of that frame is kept: missing perception means no spray. docs/SPRAYING.md
gives the measured consequence; the spec's image share of the region is :func:`image_share`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check
from agrinav.spray import geometry

Line = tuple[np.ndarray, float]  # (unit normal n, offset d): the points p with n . p = d (geometry.row_line)


@dataclass
class RoiParams:
    """Weed boxes outside the row corridor are dropped (the bridge's ROI; off by default, see module doc)."""

    enabled: bool = False  # drop weed boxes whose ground footprint does not reach into the row corridor (rice: never)
    margin_m: float = 0.0  # m; the corridor widened by this beyond each row line (negative: narrowed)
    row_max_age_s: float = 0.5  # s; the row state used must be stamped this close to the image (a frame may wait 0.3 s for its pose)

    def validate(self) -> None:
        check(math.isfinite(self.margin_m) and abs(self.margin_m) <= 1.0, "margin_m", "must be in [-1, 1] m")
        check(self.row_max_age_s > 0, "row_max_age_s", "must be > 0 s")


def corridor_quad(left: Line, right: Line, x_min: float, x_max: float, margin_m: float = 0.0) -> np.ndarray | None:
    """(4, 2) counter-clockwise quadrilateral of the corridor between the lines over x in [x_min, x_max].

    None when there is no such corridor: a line runs across the heading (within 1 degree), or the left
    line is not left of the right one at both ends."""
    (nl, dl), (nr, dr) = left, right
    if not (x_max > x_min and all(np.isfinite(v).all() for v in (nl, nr, dl, dr, x_min, x_max))):
        return None
    if min(nl[1], nr[1]) <= math.sin(math.radians(1.0)):
        return None
    dl, dr = dl + margin_m, dr - margin_m

    def y(n, d, x):
        return (d - n[0] * x) / n[1]

    xs = np.array([x_min, x_max])
    yl, yr = y(nl, dl, xs), y(nr, dr, xs)
    if not (yl > yr).all():
        return None
    return np.array([[x_min, yr[0]], [x_max, yr[1]], [x_max, yl[1]], [x_min, yl[0]]])


def in_roi(footprints: np.ndarray, region: np.ndarray | None) -> np.ndarray:
    """(N, 4, 2) ground footprints -> (N,) bool: the footprint is finite and overlaps ``region``."""
    fp = np.asarray(footprints, np.float64).reshape(-1, 4, 2)
    if region is None or len(fp) == 0:
        return np.zeros(len(fp), bool)
    finite = np.isfinite(fp).all(axis=(1, 2))
    return finite & geometry.overlaps(fp, np.asarray(region, np.float64).reshape(1, 4, 2))[:, 0]


def image_share(camera, region: np.ndarray, step_px: int = 2) -> float:
    """Share of ``camera``'s image pixels whose ground point lies in ``region`` (the spec's ROI mask area)."""
    w, h = camera.params.width, camera.params.height
    u, v = np.meshgrid(np.arange(step_px / 2, w, step_px), np.arange(step_px / 2, h, step_px))
    g = camera.pixel_to_ground(np.column_stack([u.ravel(), v.ravel()]))
    ok = np.isfinite(g).all(axis=1)
    inside = np.zeros(len(g), bool)
    if ok.any():
        q = np.asarray(region, np.float64).reshape(4, 2)
        e = np.roll(q, -1, axis=0) - q
        rel = g[ok][:, None, :] - q[None, :, :]
        cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
        inside[ok] = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)
    return float(inside.mean())
