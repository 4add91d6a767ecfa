"""Row-detection benchmarks: speed/accuracy on synthetic paddy scans, accuracy on real TerraSentia frames.

* :func:`bench_row_detection` - synthetic 1080-beam, 270 deg, 8 m scans of a rice-paddy corridor
  (self-contained ray caster, :func:`synth_paddy_scan`), timing our
  :func:`agrinav.navigation.rows.detect_rows` against the same pipeline built from scikit-learn
  ``KMeans`` + ``RANSACRegressor`` (:func:`sklearn_detect_rows`) in one run, with the centerline
  offset/angle error of both.
* :func:`eval_terrasentia` - our detector on the hand-labelled real TerraSentia 2-D LiDAR frames
  (``terrasentia_rows/field1.jsonl``), scored against the labelled left/right lines.

Run: ``python -m agrinav.bench.rows [path/to/field1.jsonl]`` (prints JSON).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from agrinav.navigation.rows import (
    LineFit,
    RowDetection,
    RowDetectorParams,
    RowPrior,
    centerline_from_lines,
    detect_rows,
    detect_rows_from_points,
    row_confidence,
    scan_to_points,
)

# ---------------------------------------------------------------- synthetic paddy scans


@dataclass
class PaddyScanParams:
    """Synthetic paddy corridor and scanner (defaults: the spec's simulated field)."""

    row_spacing_m: float = 0.76  # distance between row centres (m); rows at +-0.38, +-1.14, ...
    rows_per_side: int = 3  # rows drawn on each side of the corridor
    hill_spacing_m: float = 0.15  # distance between rice hills along a row (m)
    hill_radius_m: float = 0.04  # rice hill radius (m)
    hill_radius_sigma_m: float = 0.008  # hill radius spread (m)
    hill_jitter_m: float = 0.015  # hill position jitter, each axis (m)
    missing_hill_fraction: float = 0.05  # hills missing from the row
    weeds_max: int = 3  # up to this many weeds (radius 0.02 m) in the corridor
    n_beams: int = 1080
    fov_rad: float = math.radians(270.0)
    range_max_m: float = 8.0
    range_sigma_m: float = 0.01  # range noise (m)
    dropout_fraction: float = 0.01  # beams returned as NaN
    max_offset_m: float = 0.10  # vehicle lateral offset from the corridor centre, uniform +- (m)
    max_heading_rad: float = math.radians(5.0)  # vehicle heading relative to the rows, uniform +- (rad)


def make_paddy_field(rng: np.random.Generator, p: PaddyScanParams | None = None,
                     x_min: float = -9.0, x_max: float = 9.0) -> np.ndarray:
    """Rice hills (and a few weeds) of a straight paddy corridor: (M, 3) array of world x, y, radius.

    The corridor centerline is the world line y = 0; rows at ``(k + 1/2) * row_spacing_m``.
    """
    p = p or PaddyScanParams()
    xs = np.arange(x_min, x_max, p.hill_spacing_m) + rng.uniform(0, p.hill_spacing_m)
    k = np.arange(-p.rows_per_side, p.rows_per_side)
    row_y = (k + 0.5) * p.row_spacing_m
    cx = np.repeat(xs[None, :], row_y.size, 0).ravel()
    cy = np.repeat(row_y[:, None], xs.size, 1).ravel()
    cx = cx + rng.normal(0, p.hill_jitter_m, cx.size)
    cy = cy + rng.normal(0, p.hill_jitter_m, cy.size)
    rad = np.clip(rng.normal(p.hill_radius_m, p.hill_radius_sigma_m, cx.size), 0.01, None)
    keep = rng.random(cx.size) >= p.missing_hill_fraction
    cx, cy, rad = cx[keep], cy[keep], rad[keep]
    nw = int(rng.integers(0, p.weeds_max + 1)) * max(1, int(round((x_max - x_min) / 18.0)))
    if nw:
        cx = np.concatenate([cx, rng.uniform(x_min, x_max, nw)])
        cy = np.concatenate([cy, rng.uniform(-0.15, 0.15, nw)])
        rad = np.concatenate([rad, np.full(nw, 0.02)])
    return np.column_stack((cx, cy, rad))


def cast_scan(field: np.ndarray, x: float, e: float, psi: float, rng: np.random.Generator,
              p: PaddyScanParams | None = None) -> tuple[np.ndarray, float, float]:
    """Ray-cast one LaserScan from world pose (x, e, psi) against the circles of ``field``.

    Returns ``(ranges, angle_min, angle_increment)``; no-return beams are ``inf``,
    ``dropout_fraction`` of the beams ``NaN``, ranges carry ``range_sigma_m`` noise.
    """
    p = p or PaddyScanParams()
    near = np.abs(field[:, 0] - x) <= p.range_max_m + 0.5
    cx, cy, rad = field[near, 0], field[near, 1], field[near, 2]
    # world -> base_link: translate by (x, e), rotate by -psi
    c, s = math.cos(psi), math.sin(psi)
    wx, wy = cx - x, cy - e
    bx = c * wx + s * wy
    by = -s * wx + c * wy
    inc = p.fov_rad / p.n_beams
    amin = -p.fov_rad / 2.0
    a = amin + inc * np.arange(p.n_beams)
    ux, uy = np.cos(a), np.sin(a)
    b = ux[:, None] * bx[None, :] + uy[:, None] * by[None, :]  # (beams, hills)
    disc = b * b - (bx * bx + by * by - rad * rad)[None, :]
    hit = disc >= 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
    t[t <= 0] = np.inf
    r = t.min(1)
    r = r + rng.normal(0, p.range_sigma_m, r.size)
    r[r > p.range_max_m] = np.inf
    r[rng.random(r.size) < p.dropout_fraction] = np.nan
    return r, amin, inc


def paddy_truth(e: float, psi: float, p: PaddyScanParams | None = None) -> dict:
    """Ground truth in base_link for lateral offset ``e`` and heading ``psi`` relative to the rows.

    ``centerline_offset = -e``, ``centerline_angle = phi = -psi`` (line convention of
    :mod:`agrinav.navigation.rows`); ``left_d`` / ``right_d``: the near faces of the two rows
    (row centre -+ hill radius), which is what a 2-D scanner sees.
    """
    p = p or PaddyScanParams()
    half = 0.5 * p.row_spacing_m - p.hill_radius_m
    return {"centerline_offset": -e, "centerline_angle": -psi, "left_d": half - e,
            "right_d": -half - e, "phi": -psi}


def synth_paddy_scan(rng: np.random.Generator, p: PaddyScanParams | None = None):
    """One synthetic LaserScan of a paddy corridor at a random pose (fresh field each call).

    The vehicle sits at lateral offset ``e ~ U(+-max_offset_m)`` with heading
    ``psi ~ U(+-max_heading_rad)`` relative to the rows. Returns
    ``(ranges, angle_min, angle_increment, truth)`` with ``truth`` from :func:`paddy_truth`.
    """
    p = p or PaddyScanParams()
    e = rng.uniform(-p.max_offset_m, p.max_offset_m)
    psi = rng.uniform(-p.max_heading_rad, p.max_heading_rad)
    field = make_paddy_field(rng, p)
    r, amin, inc = cast_scan(field, 0.0, e, psi, rng, p)
    return r, amin, inc, paddy_truth(e, psi, p)


# ---------------------------------------------------------------- scikit-learn baseline


def sklearn_detect_rows(
    ranges, angle_min: float, angle_increment: float, params: RowDetectorParams | None = None,
    range_min: float = 0.0, range_max: float = math.inf,
) -> RowDetection:
    """The spec pipeline built from scikit-learn: the baseline for :func:`bench_row_detection`.

    Same conversion, window, y > 0 / y < 0 split and spacing band (phi0 = 0, no angle search) as
    ours; ``sklearn.cluster.KMeans(n_clusters=kmeans_clusters, n_init=1, max_iter=kmeans_iters)``
    on y per side (cluster nearest the expected row, merge as ours); then
    ``sklearn.linear_model.RANSACRegressor(residual_threshold=t, max_trials=ransac_iterations)``
    of y on x, the line converted to (d, phi).
    """
    from sklearn.cluster import KMeans
    from sklearn.linear_model import RANSACRegressor

    params = params or RowDetectorParams()
    xy, n_bad = scan_to_points(ranges, angle_min, angle_increment, range_min, range_max)
    x, y = xy[:, 0], xy[:, 1]
    win = (x >= params.min_forward_m) & (x <= params.max_forward_m) & (np.hypot(x, y) <= params.max_range_m)
    xy = xy[win]
    half = 0.5 * params.expected_row_spacing_m
    lines = []
    for sign in (1.0, -1.0):
        side = xy[(sign * xy[:, 1]) > 0]
        side = side[np.abs(side[:, 1] - sign * half) <= params.spacing_tolerance_m]
        if side.shape[0] < params.min_inliers:
            lines.append(None)
            continue
        km = KMeans(n_clusters=params.kmeans_clusters, n_init=1, max_iter=max(1, params.kmeans_iters),
                    random_state=params.seed).fit(side[:, 1:2])
        cen = km.cluster_centers_[:, 0]
        cnt = np.bincount(km.labels_, minlength=cen.size)
        dist = np.where(cnt >= params.min_inliers, np.abs(cen - sign * half), np.inf)
        row = int(np.argmin(dist))
        keep = np.abs(cen - cen[row]) <= params.kmeans_merge_m
        pts = side[keep[km.labels_]]
        if pts.shape[0] < params.min_inliers:
            lines.append(None)
            continue
        try:
            rr = RANSACRegressor(residual_threshold=params.ransac_inlier_threshold_m,
                                 max_trials=params.ransac_iterations, random_state=params.seed)
            rr.fit(pts[:, :1], pts[:, 1])
        except ValueError:
            lines.append(None)
            continue
        slope = float(rr.estimator_.coef_[0])
        icpt = float(rr.estimator_.intercept_)
        phi = math.atan(slope)
        lines.append((icpt * math.cos(phi), phi, int(rr.inlier_mask_.sum())))
    det = RowDetection(n_invalid_beams=n_bad, n_points=int(xy.shape[0]))
    if lines[0] is not None and lines[1] is not None:
        (dl, pl, il), (dr, pr, ir) = lines
        det.centerline_offset, det.centerline_angle, det.row_width = centerline_from_lines(dl, pl, dr, pr)
        det.left = LineFit(dl, pl, il, 0.0, il)
        det.right = LineFit(dr, pr, ir, 0.0, ir)
        det.confidence = row_confidence(det.left, det.right, det.row_width, params)
    return det


# ---------------------------------------------------------------- benchmark


def _timed(fn, scans, repeats: int = 1):
    out, times = [], []
    for r, amin, inc, _ in scans:
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            det = fn(r, amin, inc)
            best = min(best, time.perf_counter() - t0)
        times.append(best * 1e3)
        out.append(det)
    return out, np.array(times)


def _errors(dets, scans):
    off, ang, ok = [], [], []
    for det, (_, _, _, truth) in zip(dets, scans):
        both = det.left is not None and det.right is not None
        ok.append(both)
        if both:
            off.append(abs(det.centerline_offset - truth["centerline_offset"]))
            ang.append(abs(det.centerline_angle - truth["centerline_angle"]))
    off, ang = np.array(off), np.array(ang)

    def stats(a, scale=1.0):
        if a.size == 0:
            return {"mean": None, "median": None, "p95": None}
        return {"mean": float(a.mean() * scale), "median": float(np.median(a) * scale),
                "p95": float(np.percentile(a, 95) * scale)}

    return {"both_rows_rate": float(np.mean(ok)), "offset_error_m": stats(off),
            "angle_error_deg": stats(ang, 180.0 / math.pi),
            "confidence_mean": float(np.mean([d.confidence for d in dets]))}


def bench_row_detection(n_scans: int = 200, seed: int = 0, n_sklearn: int | None = None) -> dict:
    """Median time per scan and accuracy of ours vs the scikit-learn pipeline, in one run.

    ``n_scans`` synthetic scans (:func:`synth_paddy_scan`, seed ``seed``). Ours is timed
    without a prior (prior-free corridor search, the default and slowest path) and with a prior
    (tracking mode: the true lines plus N(0, 3 cm) / N(0, 0.02 rad) noise, as an EKF would give); every pipeline is timed with one call per scan
    (``time.perf_counter``, after one warm-up call); scikit-learn on the first
    ``n_sklearn`` scans (default all), once limited to one thread (``threadpoolctl``; on tiny
    inputs this is scikit-learn's fastest setting and the number the ratio uses) and once with its
    default thread pool (``sklearn_default_threads_median_ms``, which suffers badly from OpenMP
    contention when the machine is busy).
    """
    rng = np.random.default_rng(seed)
    scans = [synth_paddy_scan(rng) for _ in range(n_scans)]
    params = RowDetectorParams()
    # warm caches / imports
    detect_rows(scans[0][0], scans[0][1], scans[0][2], params)
    ours, t_ours = _timed(lambda r, a, i: detect_rows(r, a, i, params), scans, repeats=1)
    priors = [RowPrior((t["left_d"], t["phi"]), (t["right_d"], t["phi"])) for *_, t in scans]
    # tracking mode: the prior is a noisy version of the truth (as an EKF would give)
    prng = np.random.default_rng(seed + 1)
    noisy = [
        RowPrior((p.left[0] + prng.normal(0, 0.03), p.left[1] + prng.normal(0, 0.02)),
                 (p.right[0] + prng.normal(0, 0.03), p.right[1] + prng.normal(0, 0.02)))
        for p in priors
    ]
    it = iter(noisy)
    trk, t_trk = _timed(lambda r, a, i: detect_rows(r, a, i, params, prior=next(it)), scans, repeats=1)
    from threadpoolctl import threadpool_limits

    sk_scans = scans[: (n_sklearn or n_scans)]
    sklearn_detect_rows(*sk_scans[0][:3], params)  # warm the import
    with threadpool_limits(1):
        sk, t_sk = _timed(lambda r, a, i: sklearn_detect_rows(r, a, i, params), sk_scans, repeats=1)
    _, t_sk_thr = _timed(lambda r, a, i: sklearn_detect_rows(r, a, i, params), sk_scans, repeats=1)
    med_ours, med_sk = float(np.median(t_ours)), float(np.median(t_sk))
    return {
        "n_scans": n_scans,
        "n_sklearn_scans": len(sk_scans),
        "seed": seed,
        "beams": int(scans[0][0].size),
        "ours_median_ms": med_ours,
        "ours_p95_ms": float(np.percentile(t_ours, 95)),
        "ours_with_prior_median_ms": float(np.median(t_trk)),
        "sklearn_median_ms": med_sk,
        "sklearn_p95_ms": float(np.percentile(t_sk, 95)),
        "sklearn_default_threads_median_ms": float(np.median(t_sk_thr)),
        "speedup_sklearn_over_ours": med_sk / med_ours,
        "ours_accuracy": _errors(ours, scans),
        "ours_with_prior_accuracy": _errors(trk, scans),
        "sklearn_accuracy": _errors(sk, sk_scans),
    }


# ---------------------------------------------------------------- TerraSentia real data


def _label_line(pts) -> tuple[float, float]:
    (x0, y0), (x1, y1) = pts
    phi = math.atan2(y1 - y0, x1 - x0)
    phi = phi - math.pi * math.ceil((phi - math.pi / 2) / math.pi)
    return -x0 * math.sin(phi) + y0 * math.cos(phi), phi


def _y_at(d: float, phi: float, x: float) -> float:
    return (d + x * math.sin(phi)) / math.cos(phi)


def terrasentia_params(**overrides) -> RowDetectorParams:
    """Detector parameters for the TerraSentia frames (documented in docs/ROWS.md).

    Row faces about 0.61 m apart (the README's median at 0.5 m ahead), and the forward window
    limited to the 0..2 m where the rows are resolved (points behind the sensor and beyond 2 m are
    distorted or canopy clutter, see the data README's geometry caveats).
    """
    base = RowDetectorParams(expected_row_spacing_m=0.61, min_forward_m=0.0, max_forward_m=2.0)
    return replace(base, **overrides)


def eval_terrasentia(path: str | os.PathLike | None = None, params: RowDetectorParams | None = None,
                     x_eval_m: float = 0.5, correct_m: float = 0.10, use_prior: bool = False,
                     fixed_prior: RowPrior | None = None) -> dict:
    """Score our detector on ``field1.jsonl`` against the hand-labelled left/right lines.

    Per frame and side: the lateral offset error ``|y_det(x) - y_label(x)|`` at ``x = x_eval_m``
    ahead, and the angle error ``|phi_det - phi_label|``. ``detection_rate``: fraction of
    frame-sides with a line; ``correct_rate``: fraction with a line within ``correct_m`` at
    ``x_eval_m``; ``both_rate``: frames with both lines. ``use_prior``: feed the previous frame's
    detection as prior (the frames are 10 recording steps apart, so this is a weak tracking mode).
    ``fixed_prior``: the same prior on every frame (e.g. ``RowPrior((0.305, 0), (-0.305, 0))`` with
    ``prior_fallback=False`` reproduces the spec's fixed y > 0 / y < 0 split and |y| band).
    Points closer than 0.05 m (zero readings) are dropped as invalid. Path default:
    ``$AGRINAV_DATA_DIR/terrasentia_rows/field1.jsonl``, else ``/work/shared/data/...``.
    """
    if path is None:
        root = os.environ.get("AGRINAV_DATA_DIR", "/work/shared/data")
        path = Path(root) / "terrasentia_rows" / "field1.jsonl"
    params = params or terrasentia_params()
    recs = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    off, ang, det_n, corr_n, both_n, conf, times = [], [], 0, 0, 0, [], []
    prior = fixed_prior
    for rec in recs:
        xy = np.asarray(rec["points"], float)
        near = np.hypot(xy[:, 0], xy[:, 1]) < 0.05
        t0 = time.perf_counter()
        det = detect_rows_from_points(xy[~near], params, prior=prior, n_invalid_beams=int(near.sum()))
        times.append((time.perf_counter() - t0) * 1e3)
        if use_prior:
            prior = det if det.confidence > 0 else fixed_prior
        conf.append(det.confidence)
        both_n += det.left is not None and det.right is not None
        for side in ("left", "right"):
            dl, pl = _label_line(rec[side])
            fit = getattr(det, side)
            if fit is None:
                continue
            det_n += 1
            e = abs(fit.lateral_at(x_eval_m) - _y_at(dl, pl, x_eval_m))
            off.append(e)
            ang.append(abs(fit.phi - pl))
            corr_n += e <= correct_m
    off, ang = np.array(off), np.array(ang)
    n = len(recs)
    return {
        "path": str(path),
        "frames": n,
        "x_eval_m": x_eval_m,
        "use_prior": use_prior,
        "fixed_prior": None if fixed_prior is None else [fixed_prior.left, fixed_prior.right],
        "expected_row_spacing_m": params.expected_row_spacing_m,
        "detection_rate": det_n / (2 * n),
        "correct_rate": corr_n / (2 * n),
        "correct_threshold_m": correct_m,
        "both_rate": both_n / n,
        "offset_error_m": {"mean": float(off.mean()), "median": float(np.median(off)),
                           "p95": float(np.percentile(off, 95))} if off.size else None,
        "angle_error_deg": {"mean": float(np.degrees(ang.mean())), "median": float(np.degrees(np.median(ang))),
                            "p95": float(np.degrees(np.percentile(ang, 95)))} if ang.size else None,
        "confidence_mean": float(np.mean(conf)),
        "median_ms_per_frame": float(np.median(times)),
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = {"bench_row_detection": bench_row_detection()}
    try:
        out["eval_terrasentia"] = eval_terrasentia(argv[0] if argv else None)
        out["eval_terrasentia_with_prior"] = eval_terrasentia(argv[0] if argv else None, use_prior=True)
    except FileNotFoundError as e:
        out["eval_terrasentia"] = f"not run: {e}"
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
