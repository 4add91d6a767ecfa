"""A transplanted paddy field: rows of rice hills with weeds between them.

Frames (REP-103/105): the ``map`` frame is a local ENU plane, x east, y north, z up, metres.

**Corridor.** The vehicle drives the corridor between the two central rows. Its centreline starts at
(0, 0) heading +x. Points are addressed by *corridor coordinates* (s, d): ``s`` is arc length along
the centreline (m), ``d`` the signed lateral offset from it (m, + to the left of the driving
direction).

* Straight rows (``row_curvature_radius_m == 0``)::

      x = s,   y = d,   heading = 0

* Curved rows (radius R > 0, curving LEFT, arcs concentric about (0, R))::

      theta = s / R
      x = (R - d) sin(theta),   y = R - (R - d) cos(theta),   heading = theta

  and the inverse ``theta = atan2(x, R - y)``, ``d = R - hypot(x, R - y)``, ``s = R theta``.

**Rows.** ``row_count`` row lines at lateral offsets ``d_j = (j - row_count // 2 + 0.5) *
row_spacing_m`` for j = 0 .. row_count-1 (index 0 is the right-most row), so rows
``row_count // 2 - 1`` (right) and ``row_count // 2`` (left) bound the corridor at d = -/+ spacing/2.
Every row spans corridor arc length s in [row_start_m, row_start_m + row_length_m]. Along each row the
hills are ``plant_spacing_m`` apart measured along *that row's* arc, each displaced by Gaussian
jitter (sigma ``position_jitter_m`` per axis), each missing with probability
``missing_plant_prob``; a gap removes all crop hills with s in [gap_start_m, gap_start_m + gap_length_m).

**Weeds.** A Poisson number of weeds (mean ``weed_density_per_m2`` x the inter-row area outside a
clearance band of ``weed_row_clearance_m`` either side of each row line), uniform over that area,
heights uniform in [weed_height_min_m, weed_height_max_m]. Weeds stay in a gap (only crop is missing).

Every plant is a vertical cylinder (a circle in plan at LiDAR height) with a radius and a height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check

KIND_CROP = 0  # rice hill
KIND_WEED = 1


@dataclass
class FieldParams:
    """Geometry and vegetation of the simulated paddy (defaults: transplanted rice, spec 0.76 m rows)."""

    row_spacing_m: float = 0.76  # distance between neighbouring row lines (m)
    row_count: int = 6  # number of rows (>= 2); the corridor lies between the two central ones
    row_length_m: float = 40.0  # length of every row, as corridor arc length (m)
    row_start_m: float = -2.0  # corridor arc length where rows begin (m; < 0: rows also behind the start)
    row_curvature_radius_m: float = 0.0  # corridor centreline radius (m); 0 = straight, > 0 = curving left
    gap_length_m: float = 0.0  # length of a gap in all rows (m); 0 = no gap
    gap_start_m: float = 10.0  # corridor arc length where the gap begins (m)
    plant_spacing_m: float = 0.15  # hill-to-hill distance along a row (m)
    plant_radius_m: float = 0.04  # mean hill (clump) radius at LiDAR height (m)
    plant_radius_jitter_m: float = 0.01  # hill radius varies uniformly by +/- this (m)
    plant_height_m: float = 0.45  # mean hill height (m)
    plant_height_jitter_m: float = 0.05  # sigma of hill height (m), Gaussian
    position_jitter_m: float = 0.015  # sigma of each hill's position per axis (m), Gaussian
    missing_plant_prob: float = 0.05  # probability that a hill is missing [0, 1]
    weed_density_per_m2: float = 1.0  # weeds per square metre of inter-row ground (1/m^2)
    weed_height_min_m: float = 0.05  # weed heights are uniform in [min, max] (m)
    weed_height_max_m: float = 0.35  # upper end of the weed height range (m)
    weed_radius_m: float = 0.025  # mean weed radius (m)
    weed_radius_jitter_m: float = 0.01  # weed radius varies uniformly by +/- this (m)
    weed_row_clearance_m: float = 0.05  # no weed centre closer than this to a row line (m)

    def validate(self) -> None:
        check(self.row_spacing_m > 0, "row_spacing_m", "must be > 0")
        check(self.row_count >= 2, "row_count", "must be >= 2 (the corridor needs two rows)")
        check(self.row_length_m > 0, "row_length_m", "must be > 0")
        check(math.isfinite(self.row_start_m), "row_start_m", "must be finite")
        check(self.row_curvature_radius_m >= 0, "row_curvature_radius_m", "must be >= 0 (0 = straight)")
        if self.row_curvature_radius_m > 0:
            d_max = float(np.max(np.abs(Field.row_offsets(self))))
            check(
                self.row_curvature_radius_m > d_max + self.plant_radius_m + self.position_jitter_m * 4,
                "row_curvature_radius_m",
                f"must exceed the field's half width ({d_max:.2f} m) so every row is an arc",
            )
            r = self.row_curvature_radius_m
            check(
                abs(self.row_start_m) / r < math.pi * 0.95 and abs(self.row_start_m + self.row_length_m) / r < math.pi * 0.95,
                "row_length_m",
                "curved rows must turn through less than +/- 171 degrees from the start",
            )
        check(self.gap_length_m >= 0, "gap_length_m", "must be >= 0")
        check(math.isfinite(self.gap_start_m), "gap_start_m", "must be finite")
        check(self.plant_spacing_m > 0, "plant_spacing_m", "must be > 0")
        check(self.plant_radius_m > 0, "plant_radius_m", "must be > 0")
        check(
            0 <= self.plant_radius_jitter_m < self.plant_radius_m,
            "plant_radius_jitter_m",
            "must be >= 0 and < plant_radius_m",
        )
        check(self.plant_height_m > 0, "plant_height_m", "must be > 0")
        check(self.plant_height_jitter_m >= 0, "plant_height_jitter_m", "must be >= 0")
        check(self.position_jitter_m >= 0, "position_jitter_m", "must be >= 0")
        check(0.0 <= self.missing_plant_prob <= 1.0, "missing_plant_prob", "must be in [0, 1]")
        check(self.weed_density_per_m2 >= 0, "weed_density_per_m2", "must be >= 0")
        check(self.weed_height_min_m >= 0, "weed_height_min_m", "must be >= 0")
        check(
            self.weed_height_max_m >= self.weed_height_min_m,
            "weed_height_max_m",
            "must be >= weed_height_min_m",
        )
        check(self.weed_radius_m > 0, "weed_radius_m", "must be > 0")
        check(
            0 <= self.weed_radius_jitter_m < self.weed_radius_m,
            "weed_radius_jitter_m",
            "must be >= 0 and < weed_radius_m",
        )
        check(
            0 <= self.weed_row_clearance_m < self.row_spacing_m / 2,
            "weed_row_clearance_m",
            "must be >= 0 and < row_spacing_m / 2",
        )
        # the simulator holds every plant in memory: refuse a field it could not (1e9 weeds / m^2 asked for
        # 983 GiB before this check)
        hills = self.row_count * self.row_length_m / self.plant_spacing_m
        check(hills <= MAX_PLANTS, "row_length_m",
              f"the field would hold {hills:.3g} rice hills ({self.row_count} rows of {self.row_length_m:g} m, one "
              f"every {self.plant_spacing_m:g} m); the simulator keeps at most {MAX_PLANTS:,}: shorten the rows")
        weeds = self.weed_density_per_m2 * self.row_length_m * self.row_spacing_m * (self.row_count - 1)
        check(weeds <= MAX_PLANTS, "weed_density_per_m2",
              f"the field would hold {weeds:.3g} weeds; the simulator keeps at most {MAX_PLANTS:,}: lower the "
              f"density or shorten the rows")


MAX_PLANTS = 2_000_000  # hills, and weeds, a simulated field may hold (memory; a 1 km x 12-row field has 80,000)


def _as_generator(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def _out(a: np.ndarray):
    """Return a 0-d result as a Python float, arrays unchanged."""
    return float(a) if np.ndim(a) == 0 else a


@dataclass
class Field:
    """Plants of one generated field (all arrays have one entry per plant).

    ``kind`` is KIND_CROP (0) or KIND_WEED (1); ``row`` is the row index of a crop hill, -1 for a weed.
    ``row_offsets_m[j]`` is row j's lateral offset d_j from the corridor centreline (m, + left).
    """

    params: FieldParams
    plants_x: np.ndarray
    plants_y: np.ndarray
    radius: np.ndarray
    height: np.ndarray
    kind: np.ndarray
    row: np.ndarray
    row_offsets_m: np.ndarray

    # -- geometry
    @staticmethod
    def row_offsets(params: FieldParams) -> np.ndarray:
        j = np.arange(params.row_count)
        return (j - params.row_count // 2 + 0.5) * params.row_spacing_m

    @property
    def left_row_index(self) -> int:
        """Index of the row bounding the corridor on the left (d = +spacing/2)."""
        return self.params.row_count // 2

    @property
    def right_row_index(self) -> int:
        """Index of the row bounding the corridor on the right (d = -spacing/2)."""
        return self.params.row_count // 2 - 1

    def frenet_to_xy(self, s, d):
        """Corridor coordinates (s, d) -> map (x, y, heading). Vectorized; see the module docstring."""
        s = np.asarray(s, float)
        d = np.asarray(d, float)
        r = self.params.row_curvature_radius_m
        if r <= 0:
            return _out(s + 0.0 * d), _out(d + 0.0 * s), _out(np.zeros(np.broadcast(s, d).shape))
        th = s / r
        rho = r - d
        return _out(rho * np.sin(th)), _out(r - rho * np.cos(th)), _out(th + 0.0 * d)

    def corridor_coordinates(self, x, y):
        """Map (x, y) -> (s, d, heading): arc length, signed lateral offset (+ left), centreline direction.

        Straight: s = x, d = y, heading = 0. Curved: theta = atan2(x, R - y), d = R - hypot(x, R - y),
        s = R theta, heading = theta (unwrapped within (-pi, pi]).
        """
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        r = self.params.row_curvature_radius_m
        if r <= 0:
            return _out(x + 0.0 * y), _out(y + 0.0 * x), _out(np.zeros(np.broadcast(x, y).shape))
        th = np.arctan2(x, r - y)
        d = r - np.hypot(x, r - y)
        return _out(r * th), _out(d), _out(th)

    def corridor_offset(self, x, y):
        """(lateral_offset_m, tangent_heading_rad) of map point(s) relative to the corridor centreline.

        lateral_offset_m is the signed distance from the centreline (+ = left of it, looking along +s);
        tangent_heading_rad is the centreline direction at the nearest centreline point (rad, ENU).
        """
        _s, d, h = self.corridor_coordinates(x, y)
        return d, h

    def corridor_point(self, s):
        """Centreline point at arc length ``s``: (x, y, heading)."""
        return self.frenet_to_xy(s, 0.0 * np.asarray(s, float))

    # -- generation
    @classmethod
    def generate(cls, params: FieldParams | None = None, seed=0) -> "Field":
        """Generate a field; ``seed`` is an int, a SeedSequence or a numpy Generator (deterministic)."""
        params = params or FieldParams()
        params.validate()
        rng = _as_generator(seed)
        p = params
        offsets = cls.row_offsets(p)
        r_c = p.row_curvature_radius_m

        xs, ys, rad, hei, kind, rows = [], [], [], [], [], []
        tmp = cls(p, *(np.zeros(0) for _ in range(6)), offsets)  # geometry helper only

        # ---- crop hills, row by row
        for j, d in enumerate(offsets):
            scale = (r_c - d) / r_c if r_c > 0 else 1.0  # row arc length per corridor arc length
            row_len = p.row_length_m * scale
            n = int(math.floor(row_len / p.plant_spacing_m + 1e-9)) + 1
            u = np.arange(n) * p.plant_spacing_m  # arc length along this row
            s = p.row_start_m + u / scale
            x, y, _h = tmp.frenet_to_xy(s, np.full(n, d))
            x = np.atleast_1d(x) + rng.normal(0.0, 1.0, n) * p.position_jitter_m
            y = np.atleast_1d(y) + rng.normal(0.0, 1.0, n) * p.position_jitter_m
            r = p.plant_radius_m + rng.uniform(-1.0, 1.0, n) * p.plant_radius_jitter_m
            h = np.maximum(p.plant_height_m + rng.normal(0.0, 1.0, n) * p.plant_height_jitter_m, 0.01)
            keep = rng.random(n) >= p.missing_plant_prob
            if p.gap_length_m > 0:
                keep &= ~((s >= p.gap_start_m) & (s < p.gap_start_m + p.gap_length_m))
            xs.append(x[keep])
            ys.append(y[keep])
            rad.append(r[keep])
            hei.append(h[keep])
            kind.append(np.full(int(keep.sum()), KIND_CROP, np.int8))
            rows.append(np.full(int(keep.sum()), j, np.int16))

        # ---- weeds in the bands between neighbouring rows, outside the clearance
        band_w = p.row_spacing_m - 2.0 * p.weed_row_clearance_m
        n_bands = p.row_count - 1
        lo_d = offsets[:-1] + p.weed_row_clearance_m  # band lower edges
        if r_c > 0:
            area = sum(p.row_length_m / r_c * ((r_c - a) ** 2 - (r_c - a - band_w) ** 2) / 2.0 for a in lo_d)
        else:
            area = p.row_length_m * band_w * n_bands
        n_w = int(rng.poisson(p.weed_density_per_m2 * area))
        if n_w > 0:
            band = rng.integers(0, n_bands, n_w)
            d = lo_d[band] + rng.random(n_w) * band_w
            s = p.row_start_m + rng.random(n_w) * p.row_length_m
            if r_c > 0:
                # uniform in area: accept with probability (R - d) / (R - d_min), then refill
                acc = rng.random(n_w) * (r_c - lo_d[0]) <= (r_c - d)
                while not acc.all():
                    m = int((~acc).sum())
                    band_m = rng.integers(0, n_bands, m)
                    d[~acc] = lo_d[band_m] + rng.random(m) * band_w
                    s[~acc] = p.row_start_m + rng.random(m) * p.row_length_m
                    acc[~acc] = rng.random(m) * (r_c - lo_d[0]) <= (r_c - d[~acc])
            x, y, _h = tmp.frenet_to_xy(s, d)
            xs.append(np.atleast_1d(x))
            ys.append(np.atleast_1d(y))
            rad.append(p.weed_radius_m + rng.uniform(-1.0, 1.0, n_w) * p.weed_radius_jitter_m)
            hei.append(rng.uniform(p.weed_height_min_m, p.weed_height_max_m, n_w))
            kind.append(np.full(n_w, KIND_WEED, np.int8))
            rows.append(np.full(n_w, -1, np.int16))

        return cls(
            params=p,
            plants_x=np.concatenate(xs),
            plants_y=np.concatenate(ys),
            radius=np.concatenate(rad),
            height=np.concatenate(hei),
            kind=np.concatenate(kind),
            row=np.concatenate(rows),
            row_offsets_m=offsets,
        )

    def __len__(self) -> int:
        return int(self.plants_x.size)
