"""Calibrated camera over a flat ground plane: pixels <-> ground points in base_link.

Frames (REP-103): base_link x forward, y left, z up, origin on the ground under the rear axle; the
camera's optical frame x right, y down, z along the optical axis. The camera sits at ``C = (x, y, z)``
in base_link, looking forward and down at ``pitch`` below the horizon (90 deg = nadir), without yaw or
roll. Its axes in base_link are

    f = (cos phi, 0, -sin phi)      optical axis
    r = (0, -1, 0)                  image right
    d = f x r = (-sin phi, 0, -cos phi)   image down

so a ground point P projects to ``u = cx + fx (P - C).r / (P - C).f``, ``v = cy + fy (P - C).d /
(P - C).f`` and a pixel's ray ``C + t (f + a r + b d)`` (``a = (u - cx) / fx``, ``b = (v - cy) / fy``)
meets the ground z = 0 at ``t = C_z / -(f + a r + b d)_z`` when that ray points down.

This is the bridge's "world-coordinate projection". The spec matches a box to the navigation LiDAR's
return at the box's pixel column; a horizontal 2-D LiDAR never sees the ground, so the ground point
comes from the camera's calibration and the flat-paddy assumption instead (docs/SPRAYING.md). A box is
mapped to the quadrilateral its four corners project to: for a plant standing on the ground that is
the ground patch the camera sees it covering, slightly longer than the plant's base in oblique views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check


@dataclass
class CameraParams:
    """Pinhole intrinsics and the camera's mounting on base_link (defaults: a nadir camera 1 m up,
    1.2 m ahead, seeing 1.15 m of ground across - the simulator's camera, inside the range the
    synthetic training images were drawn from)."""

    width: int = 256  # px
    height: int = 256  # px
    hfov_deg: float = 60.0  # deg, horizontal field of view (fx = fy = (width / 2) / tan(hfov / 2))
    x_m: float = 1.2  # m, camera position ahead of base_link
    y_m: float = 0.0  # m, camera position left of base_link
    z_m: float = 1.0  # m, camera height above the ground
    pitch_deg: float = 90.0  # deg below the horizon (90 = looking straight down)

    def validate(self) -> None:
        check(self.width > 0 and self.height > 0, "width", "image size must be > 0 px")
        check(5.0 <= self.hfov_deg <= 150.0, "hfov_deg", "must be in [5, 150] deg")
        check(self.z_m > 0, "z_m", "the camera must be above the ground (> 0 m)")
        check(0.0 < self.pitch_deg <= 90.0, "pitch_deg", "must be in (0, 90] deg below the horizon")


class GroundCamera:
    """Projection between image pixels and ground points (base_link, z = 0) of one calibrated camera."""

    def __init__(self, params: CameraParams | None = None, fx: float | None = None, fy: float | None = None,
                 cx: float | None = None, cy: float | None = None):
        p = params or CameraParams()
        p.validate()
        self.params = p
        f = (p.width / 2.0) / math.tan(math.radians(p.hfov_deg) / 2.0)
        self.fx = float(fx if fx is not None else f)
        self.fy = float(fy if fy is not None else f)
        self.cx = float(cx if cx is not None else p.width / 2.0)
        self.cy = float(cy if cy is not None else p.height / 2.0)
        phi = math.radians(p.pitch_deg)
        self.C = np.array([p.x_m, p.y_m, p.z_m])
        self.f = np.array([math.cos(phi), 0.0, -math.sin(phi)])
        self.r = np.array([0.0, -1.0, 0.0])
        self.d = np.array([-math.sin(phi), 0.0, -math.cos(phi)])

    @classmethod
    def from_camera_info(cls, info, mount: CameraParams) -> "GroundCamera":
        """Intrinsics from a CameraInfo message (``k`` row-major 3x3), mounting from ``mount``."""
        k = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        check(k[0, 0] > 0 and k[1, 1] > 0, "camera_info.k", "fx and fy must be > 0")
        p = CameraParams(width=int(info.width), height=int(info.height),
                         hfov_deg=math.degrees(2 * math.atan(info.width / 2.0 / k[0, 0])),
                         x_m=mount.x_m, y_m=mount.y_m, z_m=mount.z_m, pitch_deg=mount.pitch_deg)
        return cls(p, fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2])

    def pixel_to_ground(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) ground points (x, y) in base_link; NaN where the ray misses the ground."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        a = (uv[:, 0] - self.cx) / self.fx
        b = (uv[:, 1] - self.cy) / self.fy
        ray = self.f[None, :] + a[:, None] * self.r[None, :] + b[:, None] * self.d[None, :]
        down = ray[:, 2] < -1e-9
        t = np.where(down, self.C[2] / np.where(down, -ray[:, 2], 1.0), np.nan)
        return self.C[None, :2] + t[:, None] * ray[:, :2]

    def ground_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) ground points in base_link -> (N, 2) pixels; NaN for points behind the camera."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        P = np.column_stack([xy, np.zeros(len(xy))]) - self.C[None, :]
        zc = P @ self.f
        ok = zc > 1e-9
        zs = np.where(ok, zc, 1.0)
        u = np.where(ok, self.cx + self.fx * (P @ self.r) / zs, np.nan)
        v = np.where(ok, self.cy + self.fy * (P @ self.d) / zs, np.nan)
        return np.column_stack([u, v])

    def box_footprints(self, boxes: np.ndarray) -> np.ndarray:
        """(N, 4) xyxy pixel boxes -> (N, 4, 2) ground quadrilaterals (corners in order; NaN if off the ground)."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        corners = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [2, 3]], b[:, [0, 3]]], axis=1)  # (N, 4, 2)
        return self.pixel_to_ground(corners.reshape(-1, 2)).reshape(-1, 4, 2)

    def image_footprint(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """(4, 2) ground quadrilateral the whole image sees (NaN corners if the horizon is in view)."""
        w = self.params.width if width is None else width
        h = self.params.height if height is None else height
        return self.box_footprints(np.array([[0.0, 0.0, float(w), float(h)]]))[0]
