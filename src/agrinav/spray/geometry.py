"""Convex quadrilaterals and lines on the ground: overlap within a margin, containment, rigid transforms.

Every footprint here (a nozzle's spray patch, a plant's projected box, the camera's view) is a convex
quadrilateral given as its 4 corners in order, shape (..., 4, 2), metres.

Overlap uses the separating-axis theorem: two convex polygons are disjoint iff, on some edge normal n
of either polygon, their projections ``[min P.n, max P.n]`` do not overlap. With a margin ``m`` we call
them *apart* only if some axis shows a gap larger than ``m``: a gap g on any axis proves that the
polygons are at least g apart, so "not apart" is conservative - it may flag pairs that are slightly more
than ``m`` apart near a corner, never miss a pair that is closer than ``m``. That is the right side to
err on for the rice veto. A quadrilateral with a NaN corner (its box left the ground plane) overlaps
everything, for the same reason.
"""

from __future__ import annotations

import numpy as np


def _normals(q: np.ndarray) -> np.ndarray:
    """(N, 4, 2) polygons -> (N, 4, 2) unit edge normals."""
    e = np.roll(q, -1, axis=1) - q
    n = np.stack([-e[..., 1], e[..., 0]], axis=-1)
    norm = np.hypot(e[..., 0], e[..., 1])[..., None]
    return n / np.where(norm > 0, norm, 1.0)


# Reductions over an axis of length 4 are slow in numpy (about 5x slower than the elementwise pairs below
# for the spray node's 10 nozzles x 5,000 rice footprints), so corners are combined pairwise.

def _bounds(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 2) polygons -> their axis-aligned bounds: min (N, 2), max (N, 2). NaN corners give NaN."""
    lo = np.minimum(np.minimum(q[:, 0], q[:, 1]), np.minimum(q[:, 2], q[:, 3]))
    hi = np.maximum(np.maximum(q[:, 0], q[:, 1]), np.maximum(q[:, 2], q[:, 3]))
    return lo, hi


def _extent(q: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 4, 2) polygons on (P, K, 2) axes -> min and max of their corners' projections, each (P, K)."""
    ux, uy = axes[..., 0], axes[..., 1]
    p = [q[:, k, 0:1] * ux + q[:, k, 1:2] * uy for k in range(4)]
    return (np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3])),
            np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3])))


def overlaps(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N, 4, 2) x (M, 4, 2) -> (N, M) bool: True where a_i and b_j come closer than ``margin`` (or touch).

    Pairs whose axis-aligned bounding boxes are more than ``margin`` apart are apart (the x and y axes
    would separate them); the separating-axis test runs only on the remaining pairs.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    out = np.zeros((len(a), len(b)), dtype=bool)
    if len(a) == 0 or len(b) == 0:
        return out
    amin, amax = _bounds(a)
    bmin, bmax = _bounds(b)
    with np.errstate(invalid="ignore", over="ignore"):
        # a non-finite corner makes its polygon's bounds non-finite (NaN propagates through min / max);
        # so do corners beyond ~1e307, whose sum overflows: they overlap everything, the safe side
        bad_a = ~np.isfinite(amin[:, 0] + amin[:, 1] + amax[:, 0] + amax[:, 1])
        bad_b = ~np.isfinite(bmin[:, 0] + bmin[:, 1] + bmax[:, 0] + bmax[:, 1])
        near = (((bmin[None, :, 0] - amax[:, None, 0]) <= margin) & ((amin[:, None, 0] - bmax[None, :, 0]) <= margin)
                & ((bmin[None, :, 1] - amax[:, None, 1]) <= margin) & ((amin[:, None, 1] - bmax[None, :, 1]) <= margin))
    near &= ~bad_a[:, None] & ~bad_b[None, :]
    ii, jj = np.nonzero(near)
    if len(ii):
        pa_q, pb_q = a[ii], b[jj]  # (P, 4, 2)
        axes = np.concatenate([_normals(pa_q), _normals(pb_q)], axis=1)  # (P, 8, 2)
        alo, ahi = _extent(pa_q, axes)  # (P, 8): a's shadow on each axis
        blo, bhi = _extent(pb_q, axes)
        gap_ax = np.maximum(blo - ahi, alo - bhi)
        out[ii, jj] = ~(gap_ax > margin).any(axis=-1)
    out |= bad_a[:, None] | bad_b[None, :]
    return out


def contains(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """(N, 4, 2) outer x (M, 4, 2) inner -> (N, M) bool: every corner of inner_j lies inside outer_i.

    ``outer`` must be convex; its corners may run either way round. NaN corners contain nothing.
    """
    outer = np.asarray(outer, dtype=np.float64).reshape(-1, 4, 2)
    inner = np.asarray(inner, dtype=np.float64).reshape(-1, 4, 2)
    if len(outer) == 0 or len(inner) == 0:
        return np.zeros((len(outer), len(inner)), dtype=bool)
    e = np.roll(outer, -1, axis=1) - outer  # (N, 4, 2)
    rel = inner[None, :, :, None, :] - outer[:, None, None, :, :]  # (N, M, 4 inner corners, 4 edges, 2)
    cross = e[:, None, None, :, 0] * rel[..., 1] - e[:, None, None, :, 1] * rel[..., 0]
    inside = np.all(cross >= -1e-12, axis=(2, 3)) | np.all(cross <= 1e-12, axis=(2, 3))
    finite = np.isfinite(outer).all(axis=(1, 2))[:, None] & np.isfinite(inner).all(axis=(1, 2))[None, :]
    return inside & finite


def grow(q: np.ndarray, margin: float) -> np.ndarray:
    """(N, 4, 2) convex quadrilaterals with every edge moved outwards by ``margin`` (exact offset).

    Vertex i moves by ``margin (n_a + n_b) / (1 + n_a . n_b)`` with n_a, n_b the outward unit normals
    of its two edges, which puts both edges exactly ``margin`` further out. Either winding works.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4, 2)
    if margin == 0 or len(q) == 0:
        return q.copy()
    e = np.roll(q, -1, axis=1) - q  # edge i: vertex i -> i + 1
    area2 = np.sum(q[..., 0] * np.roll(q[..., 1], -1, axis=1) - np.roll(q[..., 0], -1, axis=1) * q[..., 1], axis=1)
    sign = np.where(area2 >= 0, 1.0, -1.0)[:, None, None]  # counter-clockwise: outward normal = (e_y, -e_x)
    n = sign * np.stack([e[..., 1], -e[..., 0]], axis=-1)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n_prev = np.roll(n, 1, axis=1)  # edge i - 1 ends at vertex i
    denom = 1.0 + np.sum(n * n_prev, axis=-1, keepdims=True)
    return q + margin * (n + n_prev) / np.maximum(denom, 1e-6)


def transform(q: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Points or quadrilaterals (..., 2) in a frame at pose (x, y, yaw) -> the parent frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    q = np.asarray(q, dtype=np.float64)
    return np.stack([x + c * q[..., 0] - s * q[..., 1], y + s * q[..., 0] + c * q[..., 1]], axis=-1)


def rectangles(x_min, x_max, y_min, y_max) -> np.ndarray:
    """Axis-aligned rectangles -> (N, 4, 2) quadrilaterals (counter-clockwise)."""
    x0, x1, y0, y1 = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (x_min, x_max, y_min, y_max))
    x0, x1, y0, y1 = np.broadcast_arrays(x0, x1, y0, y1)
    return np.stack([np.stack([x0, y0], -1), np.stack([x1, y0], -1), np.stack([x1, y1], -1),
                     np.stack([x0, y1], -1)], axis=1)


# Lines n . p = d (n a unit normal), as (n, d): the row lines of /crop_row_state. A RowLine's
# (distance, angle) in base_link is the line with n = (-sin angle, cos angle), d = distance.

def row_line(distance: float, angle: float) -> tuple[np.ndarray, float]:
    """A row line (distance, angle) in base_link -> (n, d)."""
    return np.array([-np.sin(angle), np.cos(angle)]), float(distance)


def line_to_parent(line: tuple[np.ndarray, float], x: float, y: float, yaw: float) -> tuple[np.ndarray, float]:
    """A line in a frame at pose (x, y, yaw) -> the same line in the parent frame (e.g. base_link -> odom)."""
    n, d = line
    c, s = np.cos(yaw), np.sin(yaw)
    no = np.array([c * n[0] - s * n[1], s * n[0] + c * n[1]])
    return no, d + float(no @ np.array([x, y]))


def line_to_child(line: tuple[np.ndarray, float], x: float, y: float, yaw: float) -> tuple[np.ndarray, float]:
    """A line in the parent frame -> the same line in the frame at pose (x, y, yaw) (inverse of line_to_parent)."""
    n, d = line
    c, s = np.cos(yaw), np.sin(yaw)
    nb = np.array([c * n[0] + s * n[1], -s * n[0] + c * n[1]])
    return nb, d - float(n @ np.array([x, y]))
