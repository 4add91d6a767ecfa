"""Synthetic paddy-field images with exact rice / weed boxes (numpy + OpenCV drawing).

Scene model. A pinhole camera at height ``h`` looks at the ground plane y = 0 with pitch ``phi``
below the horizon (90 deg = nadir "top" view, 50-70 deg = "oblique" tractor view). A world point
P = (X, Y, Z) (X right, Y up, Z forward) relative to the camera centre C = (0, h, 0) projects to

    x_c = (P - C) . r,   y_c = (P - C) . d,   z_c = (P - C) . f
    u = W/2 + F x_c / z_c,   v = H/2 + F y_c / z_c,   F = (W/2) / tan(hfov/2)

with f = (0, -sin phi, cos phi) (optical axis), d = (0, -cos phi, -sin phi) (image down),
r = (1, 0, 0). Plants are built in 3-D (metres) and projected, so perspective, foreshortening and
occlusion order come out of one model.

* Rice: transplanted hills on a grid of rows (row spacing ~0.3 m, hill spacing ~0.18 m, a few missing
  hills), each a clump of thin, tapered, arching grass-like leaves.
* Weeds (label 2), three forms: broadleaf (Monochoria-like rosette of heart-shaped glossy leaves on
  petioles), sedge (Cyperus-like: upright culms topped by a star of bracts and brown spikelet
  clusters), grass (barnyard-grass-like: RESEMBLES rice - fewer, wider (x1.6-2.6), lighter, more
  spreading leaves with a pale midrib - and grows off-row).
* Green clutter that is NOT labelled: duckweed mats and specks, algae scum and filaments, straw,
  plant reflections on water (oblique view: the plant's patch mirrored about its base row; in the top
  view the mirror image lies under the plant and is not drawn), plant and boom shadows.
* Backgrounds: flooded (muddy or sky-reflecting water with ripples, Fresnel sky reflection, sun glint,
  visible submerged soil) or muddy (wet soil texture, puddles, clods, tyre tracks).
* Lighting: sunny, overcast, low sun (warm, long shadows), dark (dusk) and overexposed, plus blur,
  motion blur, sensor noise and JPEG compression.

Colour is deliberately not a class cue: plant colours of all classes are drawn from overlapping HSV
ranges with a shared per-image shift (see ``exgr.colour_separability`` for the measured overlap).

Boxes are the tight bounds (pixel-edge coordinates) of the pixels where the plant's own drawing has
coverage >= 25 % (its anti-aliased alpha > 64), clipped to the image; a plant whose visible part is
smaller than ``min_box_px`` on a side is not drawn at all, so nothing visible goes unlabelled.
Shadows, reflections and later blur are not part of a box.

Same (seed, index) -> identical image: image i is drawn from ``SeedSequence([seed, i])``.
"""

from __future__ import annotations

import colorsys
import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

from agrinav.config import check

from .sample import CLASS_NAMES, RICE, WEED, DetectionDataset, Sample

KINDS = ("rice", "broadleaf", "sedge", "grass")
LIGHTING = ("sunny", "overcast", "low_sun", "dark", "overexposed")


@dataclasses.dataclass
class SyntheticPaddyParams:
    """Scene distribution of the synthetic paddy generator (ranges are (min, max), uniform)."""

    oblique_fraction: float = 0.5  # share of oblique views when view="mixed"
    flooded_p: float = 0.6  # probability of standing water (else muddy / saturated soil)
    seedling_p: float = 0.5  # probability of the young "seedling" stage (else "tillering")
    # camera
    top_height_m: tuple[float, float] = (0.7, 1.2)  # m, camera height for the top (nadir) view
    top_pitch_deg: tuple[float, float] = (82.0, 90.0)  # deg below horizon for the top view
    oblique_height_m: tuple[float, float] = (0.6, 1.1)  # m, camera height for the oblique view
    oblique_pitch_deg: tuple[float, float] = (58.0, 75.0)  # deg below horizon for the oblique view
    hfov_deg: tuple[float, float] = (48.0, 62.0)  # deg, horizontal field of view
    # rows
    rice: bool = True  # draw the rice hills (False: weed/clutter-only scenes, for tests)
    row_spacing_m: tuple[float, float] = (0.26, 0.33)  # m between rice rows
    hill_spacing_m: tuple[float, float] = (0.15, 0.22)  # m between hills along a row
    row_yaw_deg: tuple[float, float] = (-12.0, 12.0)  # deg, row direction vs. camera forward
    hill_jitter_m: float = 0.015  # m, transplanting position noise (sigma)
    missing_hill_p: float = 0.08  # probability that a hill is missing
    # rice morphology (seedling / tillering stage)
    rice_tillers_seedling: tuple[int, int] = (4, 8)  # leaves per hill, seedling stage
    rice_tillers_tillering: tuple[int, int] = (8, 16)  # leaves per hill, tillering stage
    rice_leaf_len_seedling_m: tuple[float, float] = (0.07, 0.15)  # m leaf length, seedling stage
    rice_leaf_len_tillering_m: tuple[float, float] = (0.13, 0.28)  # m leaf length, tillering stage
    rice_leaf_width_m: tuple[float, float] = (0.004, 0.008)  # m leaf blade width
    # weeds
    weeds_per_hill: tuple[float, float] = (0.04, 0.35)  # per-image weed pressure: weeds per visible rice hill
    max_weeds: int = 12  # cap on weeds per image
    weed_free_p: float = 0.15  # probability that an image has no weed at all
    weed_kind_p: tuple[float, float, float] = (0.35, 0.3, 0.35)  # broadleaf, sedge, grass
    weed_in_row_p: float = 0.2  # probability that a broadleaf/sedge weed grows in the rice row
    grass_in_row_p: float = 0.05  # same for grass weeds (barnyard grass grows off-row)
    grass_width_factor: tuple[float, float] = (1.6, 2.6)  # grass leaf width / rice leaf width
    # clutter (never labelled)
    duckweed_p: float = 0.45  # probability of duckweed mats (flooded scenes)
    algae_p: float = 0.35  # probability of algae scum / filaments (flooded scenes)
    straw_p: float = 0.5  # probability of straw debris
    # lighting and camera effects
    lighting_p: tuple[float, float, float, float, float] = (0.3, 0.3, 0.15, 0.12, 0.13)  # see LIGHTING
    boom_shadow_p: float = 0.35  # probability of a large cast shadow (sunny / low sun)
    blur_p: float = 0.3  # probability of Gaussian blur
    blur_sigma_px: tuple[float, float] = (0.5, 1.6)  # px
    motion_blur_p: float = 0.12  # probability of vertical motion blur
    noise_sigma: tuple[float, float] = (1.0, 5.0)  # sensor noise sigma on the 0-255 scale
    jpeg_p: float = 0.5  # probability of JPEG re-compression
    jpeg_quality: tuple[int, int] = (45, 92)  # JPEG quality range
    min_box_px: float = 4.0  # px; plants whose visible box side is smaller are not drawn
    # difficult boxes (Pascal VOC's flag: not counted in evaluation, ignored in training); every box is
    # still labelled, and meta["box_truncation"] / ["box_occlusion"] / ["box_base_px"] describe each one
    difficult_base_outside: bool = True  # a plant whose base (where it enters the soil) is out of view
    difficult_occlusion: float = 0.75  # share of the plant's pixels hidden by plants in front, at or above

    def validate(self) -> None:
        for k in ("oblique_fraction", "flooded_p", "seedling_p", "missing_hill_p", "weed_free_p",
                  "weed_in_row_p", "grass_in_row_p", "duckweed_p", "algae_p", "straw_p", "boom_shadow_p",
                  "blur_p", "motion_blur_p", "jpeg_p"):
            check(0.0 <= getattr(self, k) <= 1.0, k, "must be a probability in [0, 1]")
        for k in ("top_height_m", "top_pitch_deg", "oblique_height_m", "oblique_pitch_deg", "hfov_deg",
                  "row_spacing_m", "hill_spacing_m", "row_yaw_deg", "rice_tillers_seedling",
                  "rice_tillers_tillering", "rice_leaf_len_seedling_m", "rice_leaf_len_tillering_m",
                  "rice_leaf_width_m", "weeds_per_hill", "grass_width_factor", "blur_sigma_px",
                  "noise_sigma", "jpeg_quality"):
            lo, hi = getattr(self, k)
            check(lo <= hi, k, "min must be <= max")
        check(self.top_height_m[0] > 0 and self.oblique_height_m[0] > 0, "top_height_m", "heights must be > 0")
        check(self.top_pitch_deg[1] <= 90.0 and self.oblique_pitch_deg[0] >= 30.0, "oblique_pitch_deg",
              "pitch must be in [30, 90] deg")
        check(10.0 <= self.hfov_deg[0] and self.hfov_deg[1] <= 100.0, "hfov_deg", "must be in [10, 100] deg")
        check(self.row_spacing_m[0] > 0.05 and self.hill_spacing_m[0] > 0.03, "row_spacing_m",
              "row and hill spacing must be > 5 cm / 3 cm")
        check(self.weeds_per_hill[0] >= 0, "weeds_per_hill", "must be >= 0")
        check(self.max_weeds >= 0, "max_weeds", "must be >= 0")
        check(len(self.weed_kind_p) == 3 and sum(self.weed_kind_p) > 0, "weed_kind_p", "three weights, sum > 0")
        check(len(self.lighting_p) == 5 and sum(self.lighting_p) > 0, "lighting_p", "five weights, sum > 0")
        check(self.hill_jitter_m >= 0, "hill_jitter_m", "must be >= 0")
        check(self.min_box_px >= 1.0, "min_box_px", "must be >= 1 px")
        check(0.0 < self.difficult_occlusion <= 1.0, "difficult_occlusion", "must be in (0, 1]")


# --------------------------------------------------------------------------------------------
# camera
# --------------------------------------------------------------------------------------------


class PinholeCamera:
    """Pinhole camera over the ground plane (see module docstring for the equations)."""

    def __init__(self, width: int, height: int, hfov_deg: float, height_m: float, pitch_deg: float):
        self.W, self.H = width, height
        self.F = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        self.cx, self.cy = width / 2.0, height / 2.0
        phi = math.radians(pitch_deg)
        self.h = height_m
        self.pitch_deg = pitch_deg
        self.C = np.array([0.0, height_m, 0.0])
        self.fwd = np.array([0.0, -math.sin(phi), math.cos(phi)])
        self.down = np.array([0.0, -math.cos(phi), -math.sin(phi)])
        self.right = np.array([1.0, 0.0, 0.0])

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> (N, 2) pixel coords (u, v) and depth z_c."""
        d = P - self.C
        xc, yc, zc = d @ self.right, d @ self.down, d @ self.fwd
        zs = np.maximum(zc, 1e-6)
        return np.stack([self.cx + self.F * xc / zs, self.cy + self.F * yc / zs], axis=-1), zc

    def ground(self, u: np.ndarray, v: np.ndarray):
        """Pixel coords -> ground (X, Z), depth z_c, and sin of the ray's angle to the ground."""
        a, b = (u - self.cx) / self.F, (v - self.cy) / self.F
        dx = self.fwd[0] + a * self.right[0] + b * self.down[0]
        dy = self.fwd[1] + a * self.right[1] + b * self.down[1]
        dz = self.fwd[2] + a * self.right[2] + b * self.down[2]
        dy = np.minimum(dy, -1e-3)  # rays at/above the horizon: treat as far away
        t = self.h / -dy
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        return t * dx, t * dz, t, -dy / norm


def _make_camera(rng, size: int, view: str, p: SyntheticPaddyParams) -> PinholeCamera:
    hfov = rng.uniform(*p.hfov_deg)
    if view == "top":
        return PinholeCamera(size, size, hfov, rng.uniform(*p.top_height_m), rng.uniform(*p.top_pitch_deg))
    f = (size / 2.0) / math.tan(math.radians(hfov) / 2.0)
    half_v = math.degrees(math.atan((size / 2.0) / f))
    pitch = max(rng.uniform(*p.oblique_pitch_deg), half_v + 15.0)  # keep the horizon out of view
    return PinholeCamera(size, size, hfov, rng.uniform(*p.oblique_height_m), min(pitch, 89.0))


# --------------------------------------------------------------------------------------------
# colour helpers
# --------------------------------------------------------------------------------------------


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    """OpenCV-scale HSV (h 0-180, s, v 0-255) -> RGB float array."""
    r, g, b = colorsys.hsv_to_rgb((h % 180.0) / 180.0, min(max(s, 0), 255) / 255.0, min(max(v, 0), 255) / 255.0)
    return np.array([r, g, b]) * 255.0


# HSV ranges per kind (OpenCV scale), deliberately overlapping: (h range, s range, v range)
_PLANT_HSV = {
    "rice": ((33, 49), (95, 200), (80, 195)),
    "grass": ((32, 50), (80, 190), (95, 215)),
    "broadleaf": ((34, 52), (100, 215), (70, 185)),
    "sedge": ((30, 48), (85, 200), (85, 200)),
}


class _Palette:
    """Per-image plant colour model: class ranges + a shared per-image shift (nutrients, camera)."""

    def __init__(self, rng):
        self.rng = rng
        self.dh = rng.uniform(-4, 4)
        self.ds = rng.uniform(-25, 25)
        self.dv = rng.uniform(-25, 25)

    def colour(self, kind: str, dv: float = 0.0) -> np.ndarray:
        (h0, h1), (s0, s1), (v0, v1) = _PLANT_HSV[kind]
        r = self.rng
        return _hsv(r.uniform(h0, h1) + self.dh, r.uniform(s0, s1) + self.ds, r.uniform(v0, v1) + self.dv + dv)


# --------------------------------------------------------------------------------------------
# 3-D plant geometry (vectorised). A plant is a list of parts:
#   ("poly", (n, m, 3) world outlines relative to the plant base, (n, 3) rgb)
#   ("disc", (n, 3) centres relative to the base, (n,) radii in m, (n, 3) rgb)
# --------------------------------------------------------------------------------------------

_T = np.linspace(0.0, 1.0, 7)
_TAPER_GRASS = (0.75 + 0.35 * np.sin(np.pi * _T)) * np.sqrt(np.clip(1 - _T ** 2, 0, 1))
_TAPER_STEM = np.sqrt(np.clip(1 - _T ** 3, 0, 1))


def _dirs(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), np.sin(el), ce * np.sin(az)], axis=-1)


def _leaves(base: np.ndarray, az, el, length, droop, width, taper=_TAPER_GRASS):
    """n arching leaves -> (centrelines (n, 7, 3), half-widths (n, 7), width directions (n, 3)).

    Centreline: quadratic Bezier B(t) = (1-t)^2 P0 + 2(1-t)t P1 + t^2 P2 with P1 = P0 + 0.55 L d(az, el),
    P2 = P1 + 0.5 L d(az, el - droop); half-width w/2 * taper(t); width direction horizontal, normal to az.
    """
    base = np.broadcast_to(np.asarray(base, np.float64), (len(az), 3))
    d0 = _dirs(az, el)
    d1 = _dirs(az, el - droop)
    L = np.asarray(length, np.float64)[:, None]
    p1 = base + d0 * (0.55 * L)
    p2 = p1 + d1 * (0.5 * L)
    t = _T[None, :, None]
    c = (1 - t) ** 2 * base[:, None] + 2 * (1 - t) * t * p1[:, None] + t ** 2 * p2[:, None]
    c[..., 1] = np.maximum(c[..., 1], 0.002)
    hw = 0.5 * np.asarray(width, np.float64)[:, None] * taper[None, :]
    side = np.stack([-np.sin(az), np.zeros_like(az), np.cos(az)], axis=-1)
    return c, hw, side


def _ribbons(c: np.ndarray, hw: np.ndarray, side: np.ndarray) -> np.ndarray:
    off = hw[..., None] * side[:, None, :]
    return np.concatenate([c + off, (c - off)[:, ::-1]], axis=1)


def _shade(rng, col: np.ndarray, n: int, lo: float, hi: float) -> np.ndarray:
    return col[None, :] * rng.uniform(lo, hi, (n, 1))


def _rice_hill(rng, pal: _Palette, stage: str, p: SyntheticPaddyParams) -> list:
    lo, hi = p.rice_tillers_seedling if stage == "seedling" else p.rice_tillers_tillering
    llo, lhi = p.rice_leaf_len_seedling_m if stage == "seedling" else p.rice_leaf_len_tillering_m
    n = int(rng.integers(lo, hi + 1))
    base_col = pal.colour("rice")
    width = rng.uniform(*p.rice_leaf_width_m)
    az = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n + rng.normal(0, 0.5, n)
    base = np.zeros((n, 3))
    base[:, [0, 2]] = rng.normal(0, 0.008, (n, 2))
    c, hw, side = _leaves(base, az, np.radians(rng.uniform(52, 86, n)), rng.uniform(llo, lhi, n),
                          np.radians(rng.uniform(10, 55, n)), width * rng.uniform(0.8, 1.2, n))
    cols = _shade(rng, base_col, n, 0.82, 1.15)
    old = rng.random(n) < 0.08  # older yellowing leaves
    if old.any():
        cols[old] = _hsv(rng.uniform(22, 30), rng.uniform(90, 170), rng.uniform(120, 200))
    return [("poly", _ribbons(c, hw, side), cols)]


def _grass_weed(rng, pal: _Palette, stage: str, p: SyntheticPaddyParams) -> list:
    n = int(rng.integers(3, 8))
    llo, lhi = (0.08, 0.2) if stage == "seedling" else (0.14, 0.34)
    width = rng.uniform(*p.rice_leaf_width_m) * rng.uniform(*p.grass_width_factor)
    base_col = pal.colour("grass", dv=8)
    mid_col = base_col * 0.35 + np.array([235.0, 240.0, 215.0]) * 0.65  # pale midrib
    az = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n + rng.normal(0, 0.6, n)
    base = np.zeros((n, 3))
    base[:, [0, 2]] = rng.normal(0, 0.006, (n, 2))
    c, hw, side = _leaves(base, az, np.radians(rng.uniform(25, 65, n)), rng.uniform(llo, lhi, n),
                          np.radians(rng.uniform(20, 70, n)), width * rng.uniform(0.85, 1.15, n))
    blades = _ribbons(c, hw, side)
    mids = _ribbons(c + np.array([0, 0.0005, 0]), hw * 0.18, side)
    # interleave blade, midrib so each midrib lies on its own blade
    polys = np.stack([blades, mids], axis=1).reshape(2 * n, blades.shape[1], 3)
    cols = np.stack([_shade(rng, base_col, n, 0.85, 1.12), np.repeat(mid_col[None], n, 0)], axis=1).reshape(2 * n, 3)
    parts = [("poly", polys, cols)]
    if rng.random() < 0.4:  # purplish base of barnyard grass
        parts.append(("disc", np.array([[0.0, 0.004, 0.0]]), np.array([width * 0.9]),
                      _hsv(rng.uniform(150, 175), 90, 110)[None]))
    return parts


def _heart(n: int = 20) -> np.ndarray:
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x = np.sin(th) ** 3
    y = (13 * np.cos(th) - 5 * np.cos(2 * th) - 2 * np.cos(3 * th) - np.cos(4 * th)) / 16.0
    along = (0.3125 - y) / 1.375  # 0 at the petiole notch, 1 at the tip, < 0 for the basal lobes
    return np.stack([along, x], axis=1)


_HEART = _heart()


def _broadleaf_weed(rng, pal: _Palette, stage: str, p: SyntheticPaddyParams) -> list:
    n = int(rng.integers(2, 7))
    scale = 1.0 if stage == "tillering" else 0.7
    base_col = pal.colour("broadleaf", dv=-6)
    az = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n + rng.normal(0, 0.4, n)
    c, hw, side = _leaves(np.zeros(3), az, np.radians(rng.uniform(45, 80, n)), rng.uniform(0.04, 0.12, n) * scale,
                          np.radians(rng.uniform(5, 30, n)), rng.uniform(0.003, 0.005, n), taper=_TAPER_STEM)
    cols = _shade(rng, base_col, n, 0.85, 1.1)
    petioles = _ribbons(c, hw, side)
    tip = c[:, -1]  # (n, 3)
    axis = _dirs(az + rng.normal(0, 0.3, n), np.radians(rng.uniform(-5, 40, n)))
    lb = (rng.uniform(0.03, 0.075, n) * scale)[:, None, None]
    wr = rng.uniform(0.55, 0.85, n)[:, None, None]
    blades = tip[:, None] + lb * (_HEART[None, :, :1] * axis[:, None] + wr * _HEART[None, :, 1:] * side[:, None])
    blades[..., 1] = np.maximum(blades[..., 1], 0.002)
    mid_c = tip[:, None] + axis[:, None] * (lb * 0.95) * _T[None, :, None]
    mids = _ribbons(mid_c, np.repeat(lb[:, 0] * 0.025, 7, axis=1), side)
    gloss = tip + axis * lb[:, 0] * rng.uniform(0.3, 0.5, (n, 1)) + side * (lb * wr)[:, 0] * rng.uniform(-0.2, 0.2, (n, 1))
    return [("poly", petioles, cols * 0.9), ("poly", blades, cols), ("poly", mids, cols * 0.8),
            ("disc", gloss + np.array([0, 0.0008, 0]), lb[:, 0, 0] * 0.12, np.minimum(cols * 1.35 + 40, 255))]


def _sedge_weed(rng, pal: _Palette, stage: str, p: SyntheticPaddyParams) -> list:
    scale = 1.0 if stage == "tillering" else 0.7
    base_col = pal.colour("sedge")
    spike_col = _hsv(rng.uniform(14, 30), rng.uniform(70, 170), rng.uniform(80, 170))
    parts = []
    nl = int(rng.integers(1, 4))  # basal leaves
    c, hw, side = _leaves(np.zeros(3), rng.uniform(0, 2 * np.pi, nl), np.radians(rng.uniform(40, 80, nl)),
                          rng.uniform(0.05, 0.18, nl) * scale, np.radians(rng.uniform(10, 50, nl)),
                          rng.uniform(0.003, 0.005, nl))
    parts.append(("poly", _ribbons(c, hw, side), _shade(rng, base_col, nl, 0.85, 1.1)))
    nc = int(rng.integers(1, 5))  # culms with a star of bracts and spikelets on top
    c, hw, side = _leaves(np.zeros(3), rng.uniform(0, 2 * np.pi, nc), np.radians(rng.uniform(72, 88, nc)),
                          rng.uniform(0.1, 0.32, nc) * scale, np.zeros(nc), rng.uniform(0.002, 0.0035, nc),
                          taper=_TAPER_STEM)
    parts.append(("poly", _ribbons(c, hw, side), np.repeat(base_col[None] * 0.95, nc, 0)))
    tops = c[:, -1]
    nb = rng.integers(3, 6, nc)
    btop = np.repeat(tops, nb, axis=0)
    m = len(btop)
    baz = np.concatenate([rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(k) / k for k in nb]) + rng.normal(0, 0.25, m)
    cb, hwb, sb = _leaves(btop, baz, np.radians(rng.uniform(-15, 35, m)), rng.uniform(0.03, 0.11, m) * scale,
                          np.radians(rng.uniform(10, 40, m)), rng.uniform(0.003, 0.005, m), taper=_TAPER_STEM)
    parts.append(("poly", _ribbons(cb, hwb, sb), _shade(rng, base_col, m, 0.9, 1.15)))
    ns = rng.integers(3, 9, nc)
    stop = np.repeat(tops, ns, axis=0)
    k = len(stop)
    centres = stop + rng.normal(0, 0.008, (k, 3)) * np.array([1, 0.5, 1]) + np.array([0, 0.004, 0])
    parts.append(("disc", centres, rng.uniform(0.003, 0.007, k), _shade(rng, spike_col, k, 0.8, 1.2)))
    return parts


_BUILDERS = {"rice": _rice_hill, "grass": _grass_weed, "broadleaf": _broadleaf_weed, "sedge": _sedge_weed}


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------

_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 10, endpoint=False)),
                    np.sin(np.linspace(0, 2 * np.pi, 10, endpoint=False))], axis=1)


def _project_parts(cam: PinholeCamera, parts: list, base_world: np.ndarray) -> list:
    """Project a plant's parts -> list of (polygon (m, 2) px, rgb); parts behind the camera are dropped."""
    out = []
    for kind, geom, *rest in parts:
        P = geom + base_world
        if kind == "poly":
            n, m, _ = P.shape
            uv, zc = cam.project(P.reshape(-1, 3))
            uv, zc = uv.reshape(n, m, 2), zc.reshape(n, m)
            ok = np.all(zc > 0.05, axis=1)
            out.extend((uv[i], rest[0][i]) for i in np.nonzero(ok)[0])
        else:
            radius, cols = rest
            uv, zc = cam.project(P)
            r = np.maximum(radius * cam.F / np.maximum(zc, 1e-6), 0.6)
            for i in np.nonzero(zc > 0.05)[0]:
                out.append((uv[i] + r[i] * _CIRCLE, cols[i]))
    return out


def _render(polys: list, W: int, H: int):
    """Draw polygons into a patch clipped to the image: (x0, y0, rgb float32, alpha uint8) or None."""
    if not polys:
        return None
    allp = np.concatenate([q for q, _ in polys], axis=0)
    lo = np.floor(allp.min(axis=0)).astype(int) - 1
    hi = np.ceil(allp.max(axis=0)).astype(int) + 2
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], W), min(hi[1], H)
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    col = np.empty((y1 - y0, x1 - x0, 3), np.float32)
    col[:] = polys[0][1]
    alpha = np.zeros((y1 - y0, x1 - x0), np.uint8)
    off = np.array([x0 + 0.5, y0 + 0.5], np.float64)  # pixel-edge coords -> OpenCV's pixel-centre coords
    for q, c in polys:
        pts = np.clip(np.round((q - off) * 16.0), -(1 << 20), 1 << 20).astype(np.int32)
        cv2.fillPoly(col, [pts], (float(c[0]), float(c[1]), float(c[2])), lineType=cv2.LINE_AA, shift=4)
        cv2.fillPoly(alpha, [pts], 255, lineType=cv2.LINE_AA, shift=4)
    return x0, y0, col, alpha


def tight_box(x0: int, y0: int, alpha: np.ndarray, threshold: int = 64):
    """Pixel-edge box [x1, y1, x2, y2] of the patch pixels with alpha > threshold, or None."""
    rows = np.nonzero(alpha.max(axis=1) > threshold)[0]
    if len(rows) == 0:
        return None
    cols = np.nonzero(alpha.max(axis=0) > threshold)[0]
    return [int(x0 + cols[0]), int(y0 + rows[0]), int(x0 + cols[-1] + 1), int(y0 + rows[-1] + 1)]


def _composite(img: np.ndarray, x0: int, y0: int, col: np.ndarray, alpha: np.ndarray, strength: float = 1.0):
    h, w = alpha.shape
    a = (alpha.astype(np.float32) * (strength / 255.0))[..., None]
    reg = img[y0:y0 + h, x0:x0 + w]
    reg *= 1.0 - a
    reg += col * a


def _overlap(img: np.ndarray, x0: int, y0: int, shape: tuple[int, int]):
    """(image slices, patch slices) of a patch of ``shape`` at (x0, y0), clipped to the image; None if outside."""
    H, W = img.shape[:2]
    h, w = shape
    xa, ya = max(x0, 0), max(y0, 0)
    xb, yb = min(x0 + w, W), min(y0 + h, H)
    if xb <= xa or yb <= ya:
        return None
    return (slice(ya, yb), slice(xa, xb)), (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))


def _blend(img: np.ndarray, x0: int, y0: int, col: np.ndarray, alpha: np.ndarray, strength: float):
    """Alpha-blend a patch that may lie partly outside the image."""
    ov = _overlap(img, x0, y0, alpha.shape)
    if ov is None:
        return
    im, pa = ov
    a = (alpha[pa].astype(np.float32) * (strength / 255.0))[..., None]
    reg = img[im]
    reg *= 1.0 - a
    reg += col[pa] * a


def _darken(img: np.ndarray, x0: int, y0: int, alpha: np.ndarray, strength: float):
    ov = _overlap(img, x0, y0, alpha.shape)
    if ov is None:
        return
    im, pa = ov
    a = alpha[pa].astype(np.float32) * (strength / 255.0)
    img[im] *= (1.0 - a)[..., None]


# --------------------------------------------------------------------------------------------
# background and clutter
# --------------------------------------------------------------------------------------------


class _Ground:
    """Per-pixel ground coordinates for ground-space textures."""

    def __init__(self, cam: PinholeCamera):
        u = np.arange(cam.W, dtype=np.float32) + 0.5
        v = np.arange(cam.H, dtype=np.float32) + 0.5
        uu, vv = np.meshgrid(u, v)
        self.X, self.Z, self.t, self.sinb = cam.ground(uu, vv)
        self.px_m = cam.F / self.t  # px per metre (horizontal) at each pixel
        self.x0, self.x1 = float(self.X.min()), float(self.X.max())
        self.z0, self.z1 = float(self.Z.min()), float(self.Z.max())
        self.Xn = ((self.X - self.x0) / (self.x1 - self.x0 + 1e-9)).astype(np.float32)
        self.Zn = ((self.Z - self.z0) / (self.z1 - self.z0 + 1e-9)).astype(np.float32)

    def field(self, rng, cell_m: float) -> np.ndarray:
        """Smooth N(0,1)-ish random field with correlation length ~cell_m on the ground, sampled per pixel."""
        nx = int(min(max((self.x1 - self.x0) / cell_m, 1), 400)) + 3
        nz = int(min(max((self.z1 - self.z0) / cell_m, 1), 400)) + 3
        g = rng.standard_normal((nz, nx), dtype=np.float32)
        mx = self.Xn * np.float32(nx - 3) + np.float32(1)
        mz = self.Zn * np.float32(nz - 3) + np.float32(1)
        return cv2.remap(g, mx, mz, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _background(rng, cam: PinholeCamera, gr: _Ground, flooded: bool, yaw: float) -> tuple[np.ndarray, dict]:
    H, W = cam.H, cam.W
    soil = _hsv(rng.uniform(8, 22), rng.uniform(40, 120), rng.uniform(45, 120))
    tex = 0.6 * gr.field(rng, rng.uniform(0.05, 0.15)) + 0.4 * gr.field(rng, rng.uniform(0.015, 0.03))
    img = np.empty((H, W, 3), np.float32)
    img[:] = soil
    img *= (1.0 + 0.12 * tex)[..., None]
    grain = rng.standard_normal((H, W, 1), dtype=np.float32) * np.float32(4.0)
    img += grain
    info: dict = {"background": "flooded" if flooded else "muddy"}
    sv, sa = rng.uniform(165, 240), rng.uniform(0.0, 0.2)
    sky = np.array([sv * (1 - sa), sv * (1 - 0.5 * sa), sv], np.float32)  # grey to pale blue
    if flooded:
        murk = _hsv(rng.uniform(10, 28), rng.uniform(25, 90), rng.uniform(70, 140))
        clear = rng.uniform(0.2, 0.8)  # how much submerged soil shows through
        img = img * clear + murk.astype(np.float32) * (1 - clear)
        # Fresnel sky reflection (stronger at grazing angles) modulated by cloud/sky patches
        fres = 0.02 + 0.98 * (1.0 - gr.sinb) ** 5
        patches = np.clip(0.5 + 0.5 * gr.field(rng, rng.uniform(0.3, 1.0)), 0, 1)
        refl = np.clip(fres * 2.0 + rng.uniform(0.05, 0.35) * patches, 0, 0.85).astype(np.float32)
        lam = rng.uniform(0.03, 0.1)  # ripple wavelength, m
        th = rng.uniform(0, np.pi)
        ripple = np.sin(2 * np.pi * ((gr.X * math.cos(th) + gr.Z * math.sin(th)) / lam)
                        + 3.0 * gr.field(rng, rng.uniform(0.08, 0.2))).astype(np.float32)
        ripple *= np.clip(1.0 - (1.0 / gr.px_m) / (lam / 2.0), 0, 1).astype(np.float32)
        ripple *= np.clip(0.5 + 0.5 * gr.field(rng, 0.25), 0, 1)  # calm and rippled patches
        refl = np.clip(refl * (1.0 + rng.uniform(0.05, 0.35) * ripple), 0, 0.9)
        img = img * (1 - refl[..., None]) + sky * refl[..., None]
        if rng.random() < 0.35:  # sun glint specks
            n = int(rng.integers(3, 30))
            ys, xs = rng.integers(0, H, n), rng.integers(0, W, n)
            for x, y in zip(xs, ys):
                cv2.circle(img, (int(x), int(y)), int(rng.integers(0, 2)), (255, 255, 250), -1, cv2.LINE_AA)
    else:
        puddle = gr.field(rng, rng.uniform(0.15, 0.4))
        m = np.clip((puddle - rng.uniform(0.6, 1.3)) * 3.0, 0, 1)[..., None]
        mix = rng.uniform(0.3, 0.6)
        water = sky * mix + _hsv(rng.uniform(10, 28), rng.uniform(25, 90), rng.uniform(70, 140)) * (1 - mix)
        img = img * (1 - 0.8 * m) + water * (0.8 * m)
        # clods
        for _ in range(int(rng.integers(20, 80))):
            x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
            r = max(1, int(rng.uniform(0.005, 0.02) * gr.px_m[y, x]))
            ry = max(1, int(r * gr.sinb[y, x]))
            f = rng.uniform(0.7, 1.25)
            cv2.ellipse(img, (x, y), (r, ry), rng.uniform(0, 180), 0, 360,
                        tuple(float(v) for v in soil * f), -1, cv2.LINE_AA)
        if rng.random() < 0.4:  # tyre track along the row direction
            q = gr.X * math.cos(yaw) - gr.Z * math.sin(yaw)
            qc = rng.uniform(-0.5, 0.5)
            tw = rng.uniform(0.1, 0.25)
            track = np.clip(1.0 - np.abs(q - qc) / tw, 0, 1) ** 0.5
            img *= (1.0 - 0.3 * track)[..., None]
    return img, info


def _clutter(rng, img: np.ndarray, cam: PinholeCamera, gr: _Ground, flooded: bool, p: SyntheticPaddyParams,
             pal: _Palette) -> dict:
    """Duckweed, algae, straw: green (and not) non-plant clutter that is never labelled."""
    H, W = img.shape[:2]
    info = {"duckweed": False, "algae": False, "straw": False}
    if flooded and rng.random() < p.duckweed_p:
        info["duckweed"] = True
        mat = gr.field(rng, rng.uniform(0.08, 0.3))
        cover = np.clip((mat - rng.uniform(0.3, 1.2)) * 2.5, 0, 1)
        dens = rng.uniform(0.4, 0.95)
        rnd = rng.random((H, W), dtype=np.float32)
        speck = (rnd < dens * cover).astype(np.float32)
        scatter = (rnd > 1.0 - rng.uniform(0.0005, 0.006)).astype(np.float32)
        a = np.clip(speck + scatter, 0, 1)
        a = cv2.GaussianBlur(a, (3, 3), 0.6)[..., None] * 0.95
        col = _hsv(rng.uniform(30, 46) + pal.dh, rng.uniform(150, 240), rng.uniform(140, 230))
        shade = 1.0 + np.float32(0.15) * rng.standard_normal((H, W, 1), dtype=np.float32)
        img[:] = img * (1 - a) + (col * shade) * a
    if flooded and rng.random() < p.algae_p:
        info["algae"] = True
        f = gr.field(rng, rng.uniform(0.04, 0.15))
        a = np.clip((f - rng.uniform(0.5, 1.3)) * 1.5, 0, 1)[..., None] * rng.uniform(0.35, 0.75)
        col = _hsv(rng.uniform(28, 46), rng.uniform(80, 200), rng.uniform(70, 170))
        img[:] = img * (1 - a) + col * a
        for _ in range(int(rng.integers(0, 12))):  # filaments
            pts = np.cumsum(rng.normal(0, 4, (8, 2)), axis=0) + rng.uniform(0, [W, H])
            cv2.polylines(img, [np.round(pts * 16).astype(np.int32)], False,
                          tuple(float(v) for v in col * rng.uniform(0.8, 1.2)), 1, cv2.LINE_AA, shift=4)
    if rng.random() < p.straw_p:
        info["straw"] = True
        for _ in range(int(rng.integers(3, 25))):
            X = rng.uniform(gr.x0, gr.x1)
            Z = rng.uniform(gr.z0, gr.z1)
            a = rng.uniform(0, np.pi)
            L = rng.uniform(0.03, 0.15)
            P = np.array([[X, 0.001, Z], [X + L * math.cos(a), 0.001, Z + L * math.sin(a)]])
            uv, zc = cam.project(P)
            if np.any(zc < 0.05):
                continue
            col = _hsv(rng.uniform(14, 26), rng.uniform(60, 140), rng.uniform(120, 210))
            cv2.line(img, tuple(int(v) for v in uv[0]), tuple(int(v) for v in uv[1]),
                     tuple(float(v) for v in col), 1, cv2.LINE_AA)
    return info


# --------------------------------------------------------------------------------------------
# scene
# --------------------------------------------------------------------------------------------


def _place_plants(rng, cam: PinholeCamera, gr: _Ground, p: SyntheticPaddyParams):
    """Rice hills on the row grid + weeds; returns (plants [(kind, base_world)], rows_px, info)."""
    yaw = math.radians(rng.uniform(*p.row_yaw_deg))
    cy, sy = math.cos(yaw), math.sin(yaw)
    sp = rng.uniform(*p.row_spacing_m)
    hs = rng.uniform(*p.hill_spacing_m)
    # visible ground in row coordinates (q lateral, a along), from the image border
    Xb = np.concatenate([gr.X[0], gr.X[-1], gr.X[:, 0], gr.X[:, -1]])
    Zb = np.concatenate([gr.Z[0], gr.Z[-1], gr.Z[:, 0], gr.Z[:, -1]])
    q = Xb * cy - Zb * sy
    a = Xb * sy + Zb * cy
    margin = 0.3
    qmin, qmax, amin, amax = q.min() - margin, q.max() + margin, a.min() - margin, a.max() + margin
    q0 = rng.uniform(0, sp)
    a0 = rng.uniform(0, hs)

    def world(qq, aa):
        return np.array([qq * cy + aa * sy, 0.0, -qq * sy + aa * cy])

    plants = []
    rows_q = []
    hills = []
    for k in range(int(math.floor((qmin - q0) / sp)), int(math.ceil((qmax - q0) / sp)) + 1):
        qk = q0 + k * sp
        rows_q.append(qk)
        aj = a0 + rng.normal(0, 0.01)
        for j in range(int(math.floor((amin - aj) / hs)), int(math.ceil((amax - aj) / hs)) + 1):
            if rng.random() < p.missing_hill_p:
                continue
            jit = rng.normal(0, p.hill_jitter_m, 2)
            qq, aa = qk + jit[0], aj + j * hs + jit[1]
            hills.append((qq, aa))
            if p.rice:
                plants.append(("rice", world(qq, aa)))
    # row centre lines in the image (two points on each projected line; the lines are straight)
    rows_px = []
    a_lo, a_hi = max(amin, -20.0), min(amax, 20.0)
    for qk in rows_q:
        P = np.stack([world(qk, a_lo), world(qk, a_hi)])
        uv, zc = cam.project(P)
        if np.all(zc > 0.05):
            rows_px.append(uv.round(2).tolist())
    # weed pressure scales with the number of hills in view (a wide oblique view shows more of both)
    visible = 0
    if hills:
        uvh, zch = cam.project(np.stack([world(qq, aa) for qq, aa in hills]))
        visible = int(np.sum((zch > 0.1) & (uvh[:, 0] >= 0) & (uvh[:, 0] < cam.W) & (uvh[:, 1] >= 0)
                             & (uvh[:, 1] < cam.H)))
    if rng.random() < p.weed_free_p:
        n_weeds = 0
    else:
        lam = rng.uniform(*p.weeds_per_hill) * max(visible, 4)
        n_weeds = int(min(max(rng.poisson(lam), 1), p.max_weeds))
    kp = np.asarray(p.weed_kind_p, np.float64)
    hills_a = np.asarray(hills) if hills else np.zeros((0, 2))
    for _ in range(n_weeds):
        kind = ("broadleaf", "sedge", "grass")[int(rng.choice(3, p=kp / kp.sum()))]
        in_row = rng.random() < (p.grass_in_row_p if kind == "grass" else p.weed_in_row_p)
        for _try in range(25):
            # sample where the image sees ground, biased to the visible region
            i, j = int(rng.integers(0, cam.H)), int(rng.integers(0, cam.W))
            X, Z = gr.X[i, j], gr.Z[i, j]
            qq, aa = X * cy - Z * sy, X * sy + Z * cy
            kq = round((qq - q0) / sp)
            if in_row:
                qq = q0 + kq * sp + rng.normal(0, 0.01)
                # between hills: move to a midpoint along the row
                aa = a0 + (math.floor((aa - a0) / hs) + 0.5) * hs + rng.normal(0, 0.015)
            else:
                off = rng.uniform(0.3, 0.5) * sp * (1 if rng.random() < 0.5 else -1)
                qq = q0 + kq * sp + off
            if len(hills_a):
                d = np.min(np.hypot(hills_a[:, 0] - qq, hills_a[:, 1] - aa))
                if d < 0.06 and _try < 24:
                    continue
            break
        plants.append((kind, world(qq, aa)))
    info = {"row_spacing_m": round(sp, 4), "hill_spacing_m": round(hs, 4), "row_yaw_deg": round(math.degrees(yaw), 2)}
    return plants, rows_px, yaw, info


def _lighting(rng, img: np.ndarray, mode: str, p: SyntheticPaddyParams) -> np.ndarray:
    if mode == "sunny":
        img *= rng.uniform(1.0, 1.2)
        img *= np.array([1.03, 1.0, 0.96], np.float32)
    elif mode == "overcast":
        m = img.mean()
        img[:] = img * 0.85 + m * 0.15
        img *= rng.uniform(0.8, 1.0) * np.array([0.96, 1.0, 1.05], np.float32)
    elif mode == "low_sun":
        img *= rng.uniform(0.7, 1.0) * np.array([1.18, 1.0, 0.8], np.float32)
    elif mode == "dark":
        img *= rng.uniform(0.25, 0.5)
    elif mode == "overexposed":
        img *= rng.uniform(1.5, 2.0)
        img += rng.uniform(0, 15)
    gamma = rng.uniform(0.85, 1.15)
    np.clip(img, 0, 255, out=img)
    img[:] = 255.0 * (img / 255.0) ** gamma
    return img


def _boom_shadow(rng, img: np.ndarray, strength: float):
    H, W = img.shape[:2]
    mask = np.zeros((H, W), np.float32)
    if rng.random() < 0.5:  # a straight boom / tractor edge shadow from one side
        y = rng.uniform(0.2, 0.8) * H
        pts = np.array([[0, 0], [W, 0], [W, y + rng.uniform(-0.2, 0.2) * H], [0, y]], np.float64)
        if rng.random() < 0.5:
            pts[:, 1] = H - pts[:, 1]
    else:  # irregular blob (person / implement)
        c = rng.uniform(0, [W, H])
        th = np.sort(rng.uniform(0, 2 * np.pi, 9))
        r = rng.uniform(0.15, 0.4) * W * rng.uniform(0.7, 1.3, 9)
        pts = c + np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
    cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1.0)
    k = int(rng.integers(1, 6)) * 2 + 1
    mask = cv2.GaussianBlur(mask, (k * 2 + 1, k * 2 + 1), k)
    img *= (1.0 - strength * mask)[..., None]


def _finish(rng, img: np.ndarray, mode: str, p: SyntheticPaddyParams) -> np.ndarray:
    if rng.random() < p.blur_p:
        s = rng.uniform(*p.blur_sigma_px)
        k = int(2 * math.ceil(2.5 * s) + 1)
        img = cv2.GaussianBlur(img, (k, k), s)
    if rng.random() < p.motion_blur_p:
        L = int(rng.integers(3, 8))
        ker = np.zeros((L, L), np.float32)
        ker[:, L // 2] = 1.0 / L
        img = cv2.filter2D(img, -1, ker)
    sigma = rng.uniform(*p.noise_sigma) * (2.0 if mode == "dark" else 1.0)
    img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
    out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < p.jpeg_p:
        q = int(rng.integers(p.jpeg_quality[0], p.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def render_image(seed: int, index: int, size: int = 256, view: str = "mixed",
                 params: SyntheticPaddyParams | None = None) -> Sample:
    """Draw synthetic image ``index`` of ``seed`` (deterministic) -> a :class:`Sample` (in memory)."""
    p = params or SyntheticPaddyParams()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
    if view == "mixed":
        v = "oblique" if rng.random() < p.oblique_fraction else "top"
    elif view in ("top", "oblique"):
        v = view
    else:
        raise ValueError(f"view must be top, oblique or mixed, got {view!r}")
    cam = _make_camera(rng, size, v, p)
    gr = _Ground(cam)
    flooded = bool(rng.random() < p.flooded_p)
    stage = "seedling" if rng.random() < p.seedling_p else "tillering"
    lp = np.asarray(p.lighting_p, np.float64)
    mode = LIGHTING[int(rng.choice(len(LIGHTING), p=lp / lp.sum()))]
    pal = _Palette(rng)
    plants, rows_px, yaw, row_info = _place_plants(rng, cam, gr, p)
    out, boxes, labels, kinds, bg_info, clutter, _ = render_scene(rng, cam, gr, plants, v, flooded, stage, mode, pal, p,
                                                               yaw)
    meta = {
        "source": "synthetic", "seed": int(seed), "index": int(index), "crop": "rice", "growth_stage": stage,
        "view": v, "camera_height_m": round(cam.h, 3), "camera_angle_deg": round(cam.pitch_deg, 2),
        "camera_hfov_deg": round(math.degrees(2 * math.atan(cam.W / 2 / cam.F)), 2), "lighting": mode,
        **bg_info, **clutter, **row_info, "rows_px": rows_px, "box_kinds": kinds,
    }
    return Sample(image_id=f"synth_{seed}_{index:05d}", path=None, image=out, width=size, height=size,
                  boxes=np.asarray(boxes, np.float32).reshape(-1, 4), labels=np.asarray(labels, np.int64),
                  meta=meta, difficult=difficult_boxes(meta, size, size, p))


def difficult_boxes(meta: dict, width: int, height: int, params: SyntheticPaddyParams | None = None) -> np.ndarray:
    """Difficult flags of a synthetic image's boxes from its meta (``box_base_px``, ``box_occlusion``).

    A box is difficult when the plant's base lies outside the image (``difficult_base_outside``: only
    leaves reach into view; the plant cannot be targeted from this frame and is seen whole in another)
    or when at least ``difficult_occlusion`` of its pixels are hidden by plants in front of it.
    """
    p = params or SyntheticPaddyParams()
    base = np.asarray(meta.get("box_base_px", []), np.float64).reshape(-1, 2)
    occ = np.asarray(meta.get("box_occlusion", []), np.float64).reshape(-1)
    out = occ >= p.difficult_occlusion
    if p.difficult_base_outside:
        out |= ~((base[:, 0] >= 0) & (base[:, 0] < width) & (base[:, 1] >= 0) & (base[:, 1] < height))
    return out


def render_scene(rng, cam: PinholeCamera, gr: "_Ground", plants: list, view: str, flooded: bool, stage: str,
                 mode: str, pal: "_Palette", p: SyntheticPaddyParams, yaw: float = 0.0, plant_rngs=None):
    """Draw a scene: background, clutter, ``plants`` [(kind, base_world)], lighting and camera effects.

    ``plant_rngs`` (one Generator per plant) draws each plant's shape from its own stream, so that a
    plant looks the same in every frame of a moving camera; None draws every shape from ``rng``.
    Returns (image, boxes, labels, kinds, background info, clutter info, indices of the drawn plants).
    """
    v = view
    img, bg_info = _background(rng, cam, gr, flooded, yaw)
    clutter = _clutter(rng, img, cam, gr, flooded, p, pal)
    sunny = mode in ("sunny", "low_sun")
    sun_az = rng.uniform(0, 2 * np.pi)
    sun_len = rng.uniform(0.15, 0.4) * (2.5 if mode == "low_sun" else 1.0)
    # painter's order: far to near (oblique); random for the top view
    H, W = cam.H, cam.W
    if plants:
        buv, bz = cam.project(np.stack([b for _, b in plants]))
    else:
        buv, bz = np.zeros((0, 2)), np.zeros(0)
    order = np.argsort(-bz, kind="stable") if v == "oblique" else rng.permutation(len(plants))
    boxes, labels, kinds, drawn = [], [], [], []
    owner = np.full((H, W), -1, np.int32)  # which labelled plant each pixel shows (for the occlusion)
    own_px, truncation, base_px = [], [], []
    for idx in order:
        kind, base = plants[int(idx)]
        if bz[idx] < 0.1:
            continue
        # no plant part reaches further than this from its base (m): rice leaf length x ~0.9, weeds 0.35 m
        r_m = (0.9 * (p.rice_leaf_len_seedling_m[1] if stage == "seedling" else p.rice_leaf_len_tillering_m[1])
               if kind == "rice" else 0.35)
        reach = r_m * cam.F / bz[idx]
        if not (-reach <= buv[idx, 0] <= W + reach and -reach <= buv[idx, 1] <= H + reach):
            continue
        zc0 = bz[idx:idx + 1]
        prng = rng if plant_rngs is None else plant_rngs[int(idx)]
        parts = _BUILDERS[kind](prng, pal, stage, p)
        polys = _project_parts(cam, parts, base)
        r = _render(polys, W, H)
        if r is None:
            continue
        x0, y0, col, alpha = r
        box = tight_box(x0, y0, alpha)
        if box is None:
            continue
        bx1, by1, bx2, by2 = box
        if bx2 - bx1 < p.min_box_px or by2 - by1 < p.min_box_px:
            continue  # too small to label: do not draw it either
        if flooded and v == "oblique":  # mirror image in the water: the patch flipped about the base row
            vb = int(round(buv[idx, 1]))
            _blend(img, x0, 2 * vb - (y0 + alpha.shape[0]), col[::-1] * 0.55, cv2.blur(alpha[::-1], (3, 3)),
                   rng.uniform(0.2, 0.45))
        if sunny:
            plant_px = 0.25 * cam.F / zc0[0]
            dx = int(round(math.cos(sun_az) * sun_len * plant_px))
            dy = int(round(math.sin(sun_az) * sun_len * plant_px * (1.0 if v == "top" else 0.5)))
            _darken(img, x0 + dx, y0 + dy, cv2.blur(alpha, (5, 5)), rng.uniform(0.25, 0.5))
        _composite(img, x0, y0, col, alpha)
        mine = alpha > 64  # the tight-box threshold
        owner[y0:y0 + alpha.shape[0], x0:x0 + alpha.shape[1]][mine] = len(boxes)
        own_px.append(int(mine.sum()))
        truncation.append(_truncation(polys, W, H))
        base_px.append([round(float(buv[idx, 0]), 1), round(float(buv[idx, 1]), 1)])
        boxes.append([bx1, by1, bx2, by2])
        labels.append(RICE if kind == "rice" else WEED)
        kinds.append(kind)
        drawn.append(int(idx))
    if sunny and rng.random() < p.boom_shadow_p:
        _boom_shadow(rng, img, rng.uniform(0.3, 0.55))
    img = _lighting(rng, img, mode, p)
    out = _finish(rng, img, mode, p)
    visible = np.bincount(owner[owner >= 0].ravel(), minlength=len(boxes))[:len(boxes)]
    occlusion = [1.0 - float(v) / max(n, 1) for v, n in zip(visible, own_px)]
    quality = {"box_truncation": [round(t, 3) for t in truncation], "box_occlusion": [round(o, 3) for o in occlusion],
               "box_base_px": base_px}
    return out, boxes, labels, kinds, bg_info, {**clutter, **quality}, drawn


def _truncation(polys: list, W: int, H: int) -> float:
    """Share of a plant's full projected box (all its polygons) that lies outside the W x H image."""
    allp = np.concatenate([q for q, _ in polys], axis=0)
    x1, y1 = allp.min(axis=0)
    x2, y2 = allp.max(axis=0)
    area = max((x2 - x1) * (y2 - y1), 1e-9)
    inside = max(min(x2, W) - max(x1, 0), 0.0) * max(min(y2, H) - max(y1, 0), 0.0)
    return float(min(max(1.0 - inside / area, 0.0), 1.0))


def _render_one(args) -> Sample:
    return render_image(*args)


def generate(seed: int, count: int, size: int = 256, view: str = "mixed",
             params: SyntheticPaddyParams | None = None, start: int = 0, workers: int = 1,
             progress: bool = False) -> DetectionDataset:
    """``count`` synthetic paddy images (indices start .. start+count-1) as an in-memory dataset.

    ``workers`` > 1 draws in that many processes (same images: each depends only on (seed, index)).
    Memory: size * size * 3 bytes per image (1000 images at 256 px: ~197 MB). ``progress``: a bar on
    stderr (a training set of thousands of images takes minutes to render).
    """
    from agrinav.progress import bar

    p = params or SyntheticPaddyParams()
    p.validate()
    if count < 0 or size < 32:
        raise ValueError("count must be >= 0 and size >= 32")
    idx = list(range(start, start + count))
    desc = f"rendering synthetic:{seed}:{count}"
    if workers and workers > 1 and count >= 2 * workers:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as ex:
            samples = list(bar(ex.map(_render_one, [(seed, i, size, view, p) for i in idx], chunksize=16), desc,
                               progress, total=count))
    else:
        samples = [render_image(seed, i, size, view, p) for i in bar(idx, desc, progress)]
    return DetectionDataset(samples, name=f"synthetic:{seed}:{count}:{size}" + ("" if view == "mixed" else f":{view}"),
                            class_names=CLASS_NAMES)


# --------------------------------------------------------------------------------------------
# figure
# --------------------------------------------------------------------------------------------

BOX_COLOURS = {RICE: (40, 200, 255), WEED: (255, 40, 200)}  # RGB: rice cyan-blue, weed magenta


def draw_boxes(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray, thickness: int = 1) -> np.ndarray:
    """Copy of ``image`` with boxes drawn (rice cyan-blue, weed magenta)."""
    out = np.ascontiguousarray(image.copy())
    for b, lab in zip(np.asarray(boxes), np.asarray(labels)):
        x1, y1, x2, y2 = (int(round(v)) for v in b)
        cv2.rectangle(out, (x1, y1), (max(x2 - 1, x1), max(y2 - 1, y1)), BOX_COLOURS.get(int(lab), (255, 255, 0)),
                      thickness)
    return out


def save_mosaic(dataset: DetectionDataset, path: str | Path, n: int = 12, cols: int = 4,
                tile: int = 256, with_boxes: bool = True) -> Path:
    """Save a PNG grid of the first ``n`` images with their boxes (rice cyan-blue, weed magenta)."""
    from PIL import Image

    n = min(n, len(dataset))
    rows = max(1, math.ceil(n / cols))
    canvas = np.full((rows * (tile + 4) + 4, cols * (tile + 4) + 4, 3), 255, np.uint8)
    for i in range(n):
        s = dataset[i]
        im = dataset.load_image(i)
        if with_boxes:
            im = draw_boxes(im, s.boxes, s.labels)
        sx = tile / im.shape[1]
        im = cv2.resize(im, (tile, tile), interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
        r, c = divmod(i, cols)
        canvas[4 + r * (tile + 4):4 + r * (tile + 4) + tile, 4 + c * (tile + 4):4 + c * (tile + 4) + tile] = im
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(canvas).save(path)
    return path


def render_view(rng, size: int, hfov_deg: float, height_m: float, pitch_deg: float, plants: list,
                plant_rngs: list | None = None, flooded: bool = True, stage: str = "seedling",
                lighting: str = "overcast", palette_seed: int | None = None,
                params: SyntheticPaddyParams | None = None):
    """The view of a given camera over given plants (for simulators): image, boxes, labels, drawn indices.

    ``plants``: [(kind, X, Z)] with kind in KINDS and (X right, Z forward) the plant's base on the ground
    in metres, relative to the point under the camera (the module's scene frame). ``plant_rngs``: one
    Generator per plant, so each plant keeps its shape from frame to frame; ``palette_seed`` fixes the
    plant colours of a whole run. Boxes are exact, as for the dataset images.
    """
    p = params or SyntheticPaddyParams()
    check(stage in ("seedling", "tillering"), "growth_stage", "must be seedling or tillering")
    check(lighting in LIGHTING, "lighting", f"must be one of {', '.join(LIGHTING)}")
    bad = sorted({k for k, _, _ in plants} - set(KINDS))
    check(not bad, "plants", f"unknown plant kind(s) {bad} (known: {', '.join(KINDS)})")
    cam = PinholeCamera(size, size, hfov_deg, height_m, pitch_deg)
    gr = _Ground(cam)
    pal = _Palette(np.random.default_rng(palette_seed) if palette_seed is not None else rng)
    scene = [(k, np.array([float(x), 0.0, float(z)])) for k, x, z in plants]
    view = "top" if pitch_deg >= 80.0 else "oblique"
    out, boxes, labels, _, _, _, drawn = render_scene(rng, cam, gr, scene, view, flooded, stage, lighting, pal, p,
                                                      0.0, plant_rngs)
    return (out, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64),
            np.asarray(drawn, np.int64))
