"""Simulated camera: images of the simulated field from the vehicle's true pose, with exact boxes.

The camera is the one the spraying path is calibrated for (:class:`~agrinav.fusion.camera.CameraParams`:
mounting on base_link, field of view; square images). Each frame is drawn by the synthetic paddy
renderer (:func:`~agrinav.perception.data.synthetic.render_view`) from the field's plants near the
view: rice hills as transplanted rice, each weed as a broadleaf, sedge or grass weed (drawn once per
weed from the seed). A plant's shape comes from its own random stream, so it looks the same in every
frame; background texture, clutter and noise are drawn anew per frame. Frame n of a run is
deterministic in (seed, n).

Scene frame of the renderer: X right, Z forward, from the point on the ground under the camera.
A plant at base_link (x, y) is at X = -(y - y_cam), Z = x - x_cam.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from agrinav.config import check
from agrinav.fusion.camera import CameraParams
from agrinav.msgs import Header, Image, topics
from agrinav.runtime.node import Node
from agrinav.sim.field import KIND_CROP, Field

WEED_KINDS = ("broadleaf", "sedge", "grass")


@dataclass
class CameraSensorParams:
    """Simulated camera: frame rate and scene look (the renderer's lighting and paddy condition)."""

    rate_hz: float = 2.0  # Hz; frames per second (at 0.3 m/s a ground point stays in a 1.15 m view ~4 s)
    phase_s: float = 0.013  # s; time of the first frame after start
    flooded: bool = True  # standing water (else muddy soil)
    growth_stage: str = "seedling"  # seedling | tillering (rice leaf count and length)
    lighting: str = "overcast"  # sunny | overcast | low_sun | dark | overexposed
    weed_kind_p: tuple[float, float, float] = (0.35, 0.3, 0.35)  # broadleaf, sedge, grass shares of the weeds

    def validate(self) -> None:
        check(0 < self.rate_hz <= 60, "rate_hz", "must be in (0, 60] Hz")
        check(0 <= self.phase_s < 1.0 / self.rate_hz, "phase_s", "must be in [0, 1 / rate_hz)")
        check(self.growth_stage in ("seedling", "tillering"), "growth_stage", "must be seedling or tillering")
        check(self.lighting in ("sunny", "overcast", "low_sun", "dark", "overexposed"), "lighting",
              "must be sunny, overcast, low_sun, dark or overexposed")
        check(len(self.weed_kind_p) == 3 and min(self.weed_kind_p) >= 0 and sum(self.weed_kind_p) > 0,
              "weed_kind_p", "three non-negative shares, not all zero")


class CameraSensor:
    """Renders the view of ``camera`` over ``field`` at a vehicle pose."""

    def __init__(self, field: Field, camera: CameraParams, params: CameraSensorParams | None = None, seed: int = 0):
        self.field = field
        self.camera = camera
        self.params = params or CameraSensorParams()
        self.params.validate()
        camera.validate()
        check(camera.width == camera.height, "camera.width", "the simulated camera renders square images")
        self.seed = int(seed)
        kp = np.asarray(self.params.weed_kind_p, np.float64)
        g = np.random.default_rng([self.seed, 71])
        draws = g.choice(3, size=len(field), p=kp / kp.sum())
        self.kinds = np.where(field.kind == KIND_CROP, "rice", np.asarray(WEED_KINDS)[draws])
        # culling radius about the point under the camera: the farthest corner of the view's ground
        # footprint plus the longest leaf (views that reach the horizon: 8 m)
        from agrinav.fusion.camera import GroundCamera

        view = GroundCamera(camera).image_footprint() - np.array([camera.x_m, camera.y_m])
        self.cull_m = float(np.hypot(view[:, 0], view[:, 1]).max()) + 0.5 if np.isfinite(view).all() else 8.0

    def render(self, frame: int, x: float, y: float, yaw: float):
        """(image HxWx3 uint8, boxes (N, 4), labels (N,), field plant indices (N,)) at pose (x, y, yaw)."""
        from agrinav.perception.data.synthetic import render_view

        c, s = math.cos(yaw), math.sin(yaw)
        cam = self.camera
        cx, cy = x + c * cam.x_m - s * cam.y_m, y + s * cam.x_m + c * cam.y_m  # camera ground point (map)
        near = np.flatnonzero(np.hypot(self.field.plants_x - cx, self.field.plants_y - cy) < self.cull_m)
        dx, dy = self.field.plants_x[near] - x, self.field.plants_y[near] - y
        xb, yb = c * dx + s * dy, -s * dx + c * dy
        plants = [(str(self.kinds[i]), -(yb[k] - cam.y_m), xb[k] - cam.x_m) for k, i in enumerate(near)]
        rngs = [np.random.default_rng([self.seed, 72, int(i)]) for i in near]
        img, boxes, labels, drawn = render_view(
            np.random.default_rng([self.seed, 73, int(frame)]), cam.width, cam.hfov_deg, cam.z_m, cam.pitch_deg,
            plants, rngs, flooded=self.params.flooded, stage=self.params.growth_stage, lighting=self.params.lighting,
            palette_seed=self.seed * 1009 + 74)
        return img, boxes, labels, near[drawn] if len(drawn) else np.zeros(0, np.int64)


class SimCameraNode(Node):
    """Publishes ``/camera/image`` from the world's true pose at ``rate_hz`` (stamp = exposure time)."""

    def __init__(self, world, sensor: CameraSensor, name: str = "sim_camera"):
        super().__init__(name)
        self.world = world
        self.sensor = sensor
        self.pub = self.create_publisher(Image, topics.CAMERA_IMAGE)
        self.create_timer(1.0 / sensor.params.rate_hz, self._on_timer)
        self.frame = 0
        self.truth: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []  # (t, boxes, labels, plant ids)
        self.render_ms: list[float] = []  # wall time of each frame's rendering

    def attach(self, transport) -> None:
        from agrinav.sim.node import attach_phased

        attach_phased(self, transport, [self.sensor.params.phase_s])

    def last_truth_detections(self) -> dict:
        """The last frame's true boxes as detector output (score 1): the "oracle" detector."""
        _, boxes, labels, _ = self.truth[-1] if self.truth else (0, np.zeros((0, 4)), np.zeros(0, np.int64), None)
        return {"boxes": boxes, "scores": np.ones(len(labels)), "labels": labels}

    def _on_timer(self) -> None:
        t = self.now()
        self.world.advance(t)
        veh = self.world.vehicle
        t0 = time.perf_counter()
        img, boxes, labels, ids = self.sensor.render(self.frame, veh.x, veh.y, veh.yaw)
        self.render_ms.append((time.perf_counter() - t0) * 1e3)
        self.frame += 1
        self.truth.append((t, boxes, labels, ids))
        self.pub.publish(Image(header=Header(t, "camera"), height=img.shape[0], width=img.shape[1], data=img))
