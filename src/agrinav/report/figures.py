"""PNG figures of one ``agrinav sim`` run, drawn from the recorder's series.

The figures follow the spec's results section (Navigation): the fused position through a programmed
GNSS outage (Fig. position), the GNSS status timeline (Fig. gnss_timeline), the filtered crop rows
(Fig. croprow), the centreline tracking (Fig. centerline), the pure-pursuit output (Fig. controller),
plus a top-down field map.

Input: ``series`` maps dotted names to 1-D arrays; names sharing a prefix ("pose.", "fix.", ...) share
the prefix's ``.t`` time array. ``scenario`` is the nested scenario dict (``scenario["gnss"]["outages"]``
= ``[[t0, t1], ...]``, ``scenario["gnss"]["multipath_jumps"]`` = ``[[t, dx, dy], ...]``).

A figure whose required series are missing, empty or of mismatched length is skipped with a logged
warning; optional series (sigma bands, fixes, ground truth of the cross-track error) are drawn when
present. Drawing uses matplotlib's object API on an Agg canvas (no pyplot, no global state).

Position error, as in the spec's drift equation:

.. math::

    e(t) = \\sqrt{(x_{est}(t) - x_{gt}(t))^2 + (y_{est}(t) - y_{gt}(t))^2}

and the drift at outage end is :math:`e(t_1)` (linear interpolation of :math:`e` at the outage end
:math:`t_1`). The sigma band is :math:`x \\pm 2\\sqrt{\\sigma_x^2}`.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from PIL import Image

from agrinav.labels import RICE, WEED

logger = logging.getLogger("agrinav.report.figures")

#: Figure names in report order.
FIGURE_NAMES: tuple[str, ...] = (
    "position",
    "gnss_status",
    "crop_rows",
    "centerline",
    "controller",
    "field_map",
    "spray_map",
)

DPI = 110  # dots per inch of every PNG
NOMINAL_SPEED = 0.33  # m/s, spec's nominal pure-pursuit forward velocity
LATERAL_BAND = 0.3  # m, spec's lateral-offset bound (+-)
CONFIDENCE_REF = 0.9  # spec: row confidence stays above 0.9
ROW_SPACING_SPEC = 0.76  # m, spec's crop-row spacing (reference line on the row-width panel)
STATUS_NAMES = ("AVAILABLE", "DEGRADED", "OUTAGE")
STATUS_COLOURS = ("#2ca02c", "#ff9f1c", "#d62728")

OUTAGE_COLOUR = "#d62728"
TRUTH_COLOUR = "black"
EST_COLOUR = "#1f77b4"
CROP_COLOUR = "#2e8b3d"
WEED_COLOUR = "#a0401c"
FIX_OK_COLOUR = "#7f3fbf"
FIX_BAD_COLOUR = "#e377c2"


class MissingSeries(Exception):
    """A figure's required series is absent, empty or of the wrong length."""


# ----------------------------------------------------------------------------------------- helpers


def _get(series: Mapping[str, Any], key: str) -> np.ndarray:
    """Required 1-D float array ``series[key]``; non-finite values become NaN."""
    if key not in series or series[key] is None:
        raise MissingSeries(f"missing series {key!r}")
    a = np.asarray(series[key], dtype=float).ravel()
    if a.size == 0:
        raise MissingSeries(f"series {key!r} is empty")
    return np.where(np.isfinite(a), a, np.nan)


def _group(series: Mapping[str, Any], prefix: str, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Arrays ``prefix.t`` and ``prefix.<name>``, all required, all of ``t``'s length."""
    out = {"t": _get(series, f"{prefix}.t")}
    for n in names:
        a = _get(series, f"{prefix}.{n}")
        if a.size != out["t"].size:
            raise MissingSeries(f"series {prefix}.{n} has {a.size} samples, {prefix}.t has {out['t'].size}")
        out[n] = a
    return out


def _optional(series: Mapping[str, Any], key: str, n: int | None = None) -> np.ndarray | None:
    """``series[key]`` as in :func:`_get`, or None when absent/empty/of length other than ``n``."""
    try:
        a = _get(series, key)
    except MissingSeries:
        return None
    if n is not None and a.size != n:
        logger.warning("series %s has %d samples, expected %d; not drawn", key, a.size, n)
        return None
    return a


def _outages(scenario: Mapping[str, Any]) -> list[tuple[float, float]]:
    """Programmed outage intervals ``[(t0, t1), ...]`` from ``scenario["gnss"]["outages"]``."""
    gnss = scenario.get("gnss") if isinstance(scenario, Mapping) else None
    raw = gnss.get("outages", []) if isinstance(gnss, Mapping) else []
    out = []
    for iv in raw or []:
        try:
            t0, t1 = float(iv[0]), float(iv[1])
        except (TypeError, ValueError, IndexError):
            logger.warning("outage interval %r is not [t0, t1]; ignored", iv)
            continue
        out.append((min(t0, t1), max(t0, t1)))
    return out


def _jumps(scenario: Mapping[str, Any]) -> list[tuple[float, float, float]]:
    """Multipath jumps ``[(t, dx, dy), ...]`` from ``scenario["gnss"]["multipath_jumps"]``."""
    gnss = scenario.get("gnss") if isinstance(scenario, Mapping) else None
    raw = gnss.get("multipath_jumps", []) if isinstance(gnss, Mapping) else []
    out = []
    for j in raw or []:
        try:
            out.append((float(j[0]), float(j[1]) if len(j) > 1 else 0.0, float(j[2]) if len(j) > 2 else 0.0))
        except (TypeError, ValueError, IndexError):
            logger.warning("multipath jump %r is not [t, dx, dy]; ignored", j)
    return out


def _row_spacing(scenario: Mapping[str, Any]) -> float:
    """Row spacing for the reference line: scenario["field"]["row_spacing_m" | "row_spacing"], else the spec's."""
    fld = scenario.get("field") if isinstance(scenario, Mapping) else None
    if isinstance(fld, Mapping):
        for k in ("row_spacing_m", "row_spacing"):
            try:
                return float(fld[k])
            except (KeyError, TypeError, ValueError):
                pass
    return ROW_SPACING_SPEC


def _shade_outages(ax: Axes, outages: list[tuple[float, float]], label: bool = True) -> None:
    for i, (t0, t1) in enumerate(outages):
        ax.axvspan(t0, t1, color=OUTAGE_COLOUR, alpha=0.12, lw=0,
                   label="GNSS outage (programmed)" if (label and i == 0) else None)


def _shade_mask(ax: Axes, t: np.ndarray, mask: np.ndarray, colour: str, label: str) -> None:
    """Shade the time spans where the boolean ``mask`` holds (sample-and-hold to the next sample)."""
    m = np.asarray(mask, bool)
    if not m.any() or t.size == 0:
        return
    edges = np.flatnonzero(np.diff(np.r_[False, m, False].astype(int)))
    t_end = np.r_[t[1:], t[-1]]
    for k, (i0, i1) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[i0], t_end[i1 - 1], color=colour, alpha=0.25, lw=0, label=label if k == 0 else None)


def _new_figure(nrows: int, height: float, width: float = 10.5, sharex: bool = True) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3, lw=0.6)
    return fig, list(axes)


def _legend(ax: Axes, **kw: Any) -> None:
    """Legend outside the axes, on the right, so it never hides data."""
    if ax.get_legend_handles_labels()[0]:
        kw.setdefault("fontsize", 8)
        kw.setdefault("loc", "upper left")
        kw.setdefault("bbox_to_anchor", (1.01, 1.0))
        kw.setdefault("borderaxespad", 0.0)
        kw.setdefault("framealpha", 0.9)
        ax.legend(**kw)


def _title(scenario: Mapping[str, Any], what: str) -> str:
    name = scenario.get("name") if isinstance(scenario, Mapping) else None
    return f"{what} - scenario {name}" if name else what


def _transitions(t: np.ndarray, status: np.ndarray, value: int) -> tuple[list[float], list[float]]:
    """Times the status enters ``value`` and the times it leaves it."""
    s = np.nan_to_num(status, nan=-1).astype(int) == value
    d = np.diff(s.astype(int))
    enter = [float(t[i + 1]) for i in np.flatnonzero(d == 1)]
    leave = [float(t[i + 1]) for i in np.flatnonzero(d == -1)]
    if s.size and s[0]:
        enter.insert(0, float(t[0]))
    return enter, leave


def drift_at(t: np.ndarray, err: np.ndarray, t_query: float) -> float:
    """Error ``err`` linearly interpolated at ``t_query`` (NaN outside ``t``'s span)."""
    ok = np.isfinite(t) & np.isfinite(err)
    if not ok.any() or t_query < np.nanmin(t[ok]) or t_query > np.nanmax(t[ok]):
        return float("nan")
    return float(np.interp(t_query, t[ok], err[ok]))


# ----------------------------------------------------------------------------------------- figures


def fig_position(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """Fused x, y against ground truth with GNSS fixes, +-2 sigma and outages; position error panel."""
    p = _group(series, "pose", ("x", "y"))
    # Ground truth is sampled at pose.t; without it (replayed bags) the error panel is left out.
    gx = _optional(series, "truth.x", p["t"].size)
    gy = _optional(series, "truth.y", p["t"].size)
    has_truth = gx is not None and gy is not None
    t = p["t"]
    n = t.size
    var = {"x": _optional(series, "pose.var_x", n), "y": _optional(series, "pose.var_y", n)}
    fix_t = _optional(series, "fix.t")
    fix = None
    if fix_t is not None:
        fx = _optional(series, "fix.x", fix_t.size)
        fy = _optional(series, "fix.y", fix_t.size)
        if fx is not None and fy is not None:
            acc = _optional(series, "fix.accepted", fix_t.size)
            acc = np.ones(fix_t.size, bool) if acc is None else acc > 0.5
            fix = {"t": fix_t, "x": fx, "y": fy, "acc": acc}
    outages = _outages(scenario)
    jumps = _jumps(scenario)

    fig, axes = _new_figure(3 if has_truth else 2, 9.0 if has_truth else 6.2)
    for ax, k, truth in ((axes[0], "x", gx), (axes[1], "y", gy)):
        _shade_outages(ax, outages)
        if var[k] is not None:
            s2 = 2.0 * np.sqrt(np.clip(var[k], 0.0, None))
            ax.fill_between(t, p[k] - s2, p[k] + s2, color=EST_COLOUR, alpha=0.2, lw=0, label="EKF +-2 sigma")
        if truth is not None:
            ax.plot(t, truth, color=TRUTH_COLOUR, lw=1.2, label="ground truth")
        ax.plot(t, p[k], color=EST_COLOUR, lw=1.2, ls="--", label="EKF fused")
        if fix is not None:
            a = fix["acc"]
            if a.any():
                ax.plot(fix["t"][a], fix[k][a], ".", color=FIX_OK_COLOUR, ms=4, label="GNSS fix (accepted)")
            if (~a).any():
                ax.plot(fix["t"][~a], fix[k][~a], "x", color=FIX_BAD_COLOUR, ms=6, mew=1.5,
                        label="GNSS fix (rejected by gate)")
        ax.set_ylabel(f"{k} [m] ({'east' if k == 'x' else 'north'})")
        # scale to the positions, not to the +-2 sigma band (huge before the first fix)
        vals = [p[k]] + ([truth] if truth is not None else []) + ([fix[k]] if fix is not None else [])
        vals = np.concatenate([np.asarray(v, float).ravel() for v in vals])
        vals = vals[np.isfinite(vals)]
        if vals.size:
            lo, hi = float(vals.min()), float(vals.max())
            pad = max(0.5, 0.08 * (hi - lo))
            ax.set_ylim(lo - pad, hi + pad)
    _legend(axes[0])
    axes[0].set_title(_title(scenario, "EKF-fused position vs ground truth" if has_truth else "EKF-fused position"))
    if not has_truth:
        logger.warning("figure position: no ground truth (truth.x/truth.y); error panel left out")
        axes[-1].set_xlabel("time [s]")
        return fig

    err = np.hypot(p["x"] - gx, p["y"] - gy)
    ax = axes[2]
    _shade_outages(ax, outages)
    ax.plot(t, err, color="#444444", lw=1.2, label="position error e(t)")
    if var["x"] is not None and var["y"] is not None:
        ax.plot(t, 2.0 * np.sqrt(np.clip(var["x"] + var["y"], 0.0, None)), color=EST_COLOUR, lw=1.0,
                ls=":", label="2 sqrt(var_x + var_y)")
    for i, (tj, dx, dy) in enumerate(jumps):
        ax.axvline(tj, color=FIX_BAD_COLOUR, lw=1.0, ls="--",
                   label="multipath jump" if i == 0 else None)
    for t0, t1 in outages:
        d = drift_at(t, err, t1)
        if np.isfinite(d):
            ax.plot([t1], [d], "o", color=OUTAGE_COLOUR, ms=6, zorder=5)
            ax.annotate(f"drift at outage end\nt = {t1:.1f} s: {d:.2f} m", xy=(t1, d),
                        xytext=(10, -4), textcoords="offset points", fontsize=8, color=OUTAGE_COLOUR,
                        va="top",
                        arrowprops={"arrowstyle": "-", "color": OUTAGE_COLOUR, "lw": 0.8})
    top = float(np.nanmax(err)) if np.isfinite(err).any() else 1.0
    ax.set_ylim(0.0, max(top * 1.15, 0.1))
    ax.set_ylabel("error [m]")
    ax.set_xlabel("time [s]")
    _legend(ax)
    return fig


def fig_gnss_status(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """GNSS status step timeline, time since the last fix and the process-noise inflation factor."""
    g = _group(series, "gnss", ("status",))
    t = g["t"]
    tsf = _optional(series, "gnss.time_since_fix", t.size)
    qi = _optional(series, "gnss.q_inflation", t.size)
    outages = _outages(scenario)
    panels = 1 + (tsf is not None) + (qi is not None)
    fig, axes = _new_figure(panels, 2.6 + 2.2 * (panels - 1))

    ax = axes[0]
    _shade_outages(ax, outages)
    st = g["status"]
    ax.step(t, st, where="post", color="#333333", lw=1.4, label="status")
    for v, c in enumerate(STATUS_COLOURS):
        ax.fill_between(t, -0.5, st, where=np.nan_to_num(st, nan=-1).round() == v, step="post",
                        color=c, alpha=0.35, lw=0)
    enter, leave = _transitions(t, st, 2)
    for i, te in enumerate(enter):
        ax.axvline(te, color=OUTAGE_COLOUR, lw=1.0, ls="--", label="OUTAGE declared" if i == 0 else None)
        ax.annotate(f"{te:.1f} s", (te, 2.15), fontsize=8, color=OUTAGE_COLOUR, ha="left",
                    xytext=(3, 0), textcoords="offset points")
    for i, tl in enumerate(leave):
        ax.axvline(tl, color=STATUS_COLOURS[0], lw=1.0, ls="--", label="re-acquired" if i == 0 else None)
        ax.annotate(f"{tl:.1f} s", (tl, -0.3), fontsize=8, color=STATUS_COLOURS[0], ha="left",
                    xytext=(3, 0), textcoords="offset points")
    ax.set_yticks([0, 1, 2], STATUS_NAMES)
    ax.set_ylim(-0.5, 2.5)
    ax.set_ylabel("GNSS status")
    ax.set_title(_title(scenario, "GNSS status timeline"))
    _legend(ax)

    i = 1
    if tsf is not None:
        ax = axes[i]
        i += 1
        _shade_outages(ax, outages, label=False)
        ax.plot(t, tsf, color="#8c564b", lw=1.2, label="time since last fix")
        ax.axhline(2.0, color="#555555", lw=0.8, ls=":", label="2 s dead-reckoning threshold")
        ax.set_ylabel("time since fix [s]")
        ax.set_ylim(bottom=0.0)
        _legend(ax)
    if qi is not None:
        ax = axes[i]
        _shade_outages(ax, outages, label=False)
        ax.plot(t, qi, color="#9467bd", lw=1.2, label="Q inflation = 1 + 0.5 t_DR")
        ax.set_ylabel("Q inflation [-]")
        ax.set_ylim(bottom=0.0)
        _legend(ax)
    axes[-1].set_xlabel("time [s]")
    return fig


def fig_crop_rows(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """Filtered left/right row distances (top) and row confidence with the 0.9 reference (bottom)."""
    r = _group(series, "rows", ("left_d", "right_d", "confidence"))
    t = r["t"]
    n = t.size
    ld = _optional(series, "rows.left_detected", n)
    rd = _optional(series, "rows.right_detected", n)
    lost = _optional(series, "rows.lost", n)
    outages = _outages(scenario)

    fig, axes = _new_figure(2, 6.0)
    ax = axes[0]
    _shade_outages(ax, outages)
    ax.plot(t, r["left_d"], color="#1f77b4", lw=1.2, label="left row d (> 0)")
    ax.plot(t, r["right_d"], color="#ff7f0e", lw=1.2, label="right row d (< 0)")
    for det, d, c, side in ((ld, r["left_d"], "#1f77b4", "left"), (rd, r["right_d"], "#ff7f0e", "right")):
        if det is not None and (det < 0.5).any():
            miss = det < 0.5
            ax.plot(t[miss], d[miss], "|", color=c, ms=6, alpha=0.8,
                    label=f"{side} not detected (EKF prediction)")
    ax.axhline(0.0, color="#555555", lw=0.8)
    ax.set_ylabel("row distance d [m]")
    ax.set_title(_title(scenario, "EKF-filtered crop rows"))
    _legend(ax)

    ax = axes[1]
    _shade_outages(ax, outages)
    if lost is not None:
        _shade_mask(ax, t, lost > 0.5, "#7f7f7f", "rows lost")
    ax.plot(t, r["confidence"], color="#2ca02c", lw=1.2, label="confidence")
    ax.axhline(CONFIDENCE_REF, color="#d62728", lw=1.0, ls="--", label=f"{CONFIDENCE_REF} reference")
    ax.set_ylim(-0.02, 1.05)
    ax.set_ylabel("confidence [-]")
    ax.set_xlabel("time [s]")
    _legend(ax)
    return fig


def fig_centerline(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """Lateral offset with the +-0.3 m band and true cross-track error, heading error, row width."""
    c = _group(series, "cl", ("lateral_offset", "heading_error", "row_width"))
    t = c["t"]
    valid = _optional(series, "cl.valid", t.size)
    ok = np.ones(t.size, bool) if valid is None else valid > 0.5
    true_xt = _optional(series, "cl.true_cross_track", t.size)
    outages = _outages(scenario)

    def masked(a: np.ndarray) -> np.ndarray:
        return np.where(ok, a, np.nan)

    fig, axes = _new_figure(3, 8.0)
    ax = axes[0]
    _shade_outages(ax, outages)
    for s in (-1, 1):
        ax.axhline(s * LATERAL_BAND, color="#2ca02c", lw=1.0, ls="--",
                   label=f"+-{LATERAL_BAND} m spec band" if s == 1 else None)
    if true_xt is not None:
        ax.plot(t, true_xt, color=TRUTH_COLOUR, lw=1.0, label="true cross-track error")
    ax.plot(t, masked(c["lateral_offset"]), color=EST_COLOUR, lw=1.2, label="lateral offset (measured)")
    if not ok.all():
        _shade_mask(ax, t, ~ok, "#7f7f7f", "centreline invalid")
    ax.set_ylabel("lateral offset [m]")
    ax.set_title(_title(scenario, "Row centreline tracking"))
    _legend(ax)

    ax = axes[1]
    _shade_outages(ax, outages, label=False)
    ax.plot(t, np.degrees(masked(c["heading_error"])), color="#9467bd", lw=1.2, label="heading error")
    ax.axhline(0.0, color="#555555", lw=0.8)
    ax.set_ylabel("heading error [deg]")
    _legend(ax)

    ax = axes[2]
    _shade_outages(ax, outages, label=False)
    ax.plot(t, masked(c["row_width"]), color="#8c564b", lw=1.2, label="row width")
    sp = _row_spacing(scenario)
    ax.axhline(sp, color="#555555", lw=0.8, ls=":", label=f"row spacing {sp:.2f} m")
    ax.set_ylabel("row width [m]")
    ax.set_xlabel("time [s]")
    _legend(ax)
    return fig


def fig_controller(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """Pure-pursuit output: linear velocity with the 0.33 m/s reference, angular velocity."""
    c = _group(series, "cmd", ("v", "w"))
    t = c["t"]
    outages = _outages(scenario)
    fig, axes = _new_figure(2, 5.6)
    ax = axes[0]
    _shade_outages(ax, outages)
    ax.plot(t, c["v"], color=EST_COLOUR, lw=1.2, label="linear velocity v")
    ax.axhline(NOMINAL_SPEED, color="#d62728", lw=1.0, ls="--", label=f"nominal {NOMINAL_SPEED} m/s")
    ax.set_ylabel("v [m/s]")
    fin = np.isfinite(c["v"]).any()
    lo = min(0.0, float(np.nanmin(c["v"])) if fin else 0.0)
    hi = max(NOMINAL_SPEED, float(np.nanmax(c["v"])) if fin else 0.0)
    ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.15 * (hi - lo))
    ax.set_title(_title(scenario, "Pure pursuit controller output"))
    _legend(ax)
    ax = axes[1]
    _shade_outages(ax, outages, label=False)
    ax.plot(t, c["w"], color="#ff7f0e", lw=1.0, label="angular velocity w")
    ax.axhline(0.0, color="#555555", lw=0.8)
    ax.set_ylabel("w [rad/s]")
    ax.set_xlabel("time [s]")
    _legend(ax)
    return fig


def _zoom_window(tx: np.ndarray, ty: np.ndarray, tt: np.ndarray,
                 outages: list[tuple[float, float]]) -> tuple[float, float, float, float, str]:
    """(x0, x1, y0, y1, what) of the zoom panel: around the first outage's path, else the path start."""
    ok = np.isfinite(tx) & np.isfinite(ty)
    what = "start of path"
    sel = np.zeros(tx.size, bool)
    for t0, t1 in outages:
        sel = ok & (tt >= t0) & (tt <= t1)
        if sel.any():
            what = f"outage {t0:.0f}-{t1:.0f} s"
            break
    if not sel.any():
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return 0.0, 1.0, 0.0, 1.0, what
        dist = np.r_[0.0, np.cumsum(np.hypot(np.diff(tx[idx]), np.diff(ty[idx])))]
        sel = np.zeros(tx.size, bool)
        sel[idx[dist <= 10.0]] = True
    xs, ys = tx[sel], ty[sel]
    cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
    half = np.clip(max(xs.max() - xs.min(), ys.max() - ys.min()) / 2 + 1.5, 3.0, 12.0)
    if half == 12.0 and what.startswith("outage"):
        # Long outage: keep the window readable and centre it on the outage end (largest drift).
        cx, cy = xs[-1], ys[-1]
    return cx - half, cx + half, cy - half * 0.5, cy + half * 0.5, what


def fig_field_map(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """Top-down map: plants, true and estimated path, GNSS fixes, outage segment; whole field + zoom."""
    fx = _get(series, "field.x")
    fy = _get(series, "field.y")
    if fy.size != fx.size:
        raise MissingSeries("field.x and field.y differ in length")
    kind = _optional(series, "field.kind", fx.size)
    kind = np.zeros(fx.size) if kind is None else kind
    h = _optional(series, "field.height", fx.size)
    p = _group(series, "pose", ("x", "y"))
    tx = _optional(series, "truth.x", p["t"].size)
    ty = _optional(series, "truth.y", p["t"].size)
    fix_t = _optional(series, "fix.t")
    fix = None
    if fix_t is not None:
        gx = _optional(series, "fix.x", fix_t.size)
        gy = _optional(series, "fix.y", fix_t.size)
        if gx is not None and gy is not None:
            acc = _optional(series, "fix.accepted", fix_t.size)
            fix = (gx, gy, np.ones(fix_t.size, bool) if acc is None else acc > 0.5)
    outages = _outages(scenario)

    if h is not None and np.isfinite(h).any() and np.nanmax(h) > 0:
        hn = np.clip(np.nan_to_num(h / np.nanmax(h), nan=0.5), 0.1, 1.0)
    else:
        hn = np.full(fx.size, 0.6)
    weed = kind > 0.5
    path_x = tx if tx is not None else p["x"]
    path_y = ty if ty is not None else p["y"]

    allx = np.concatenate([fx, p["x"], path_x])
    ally = np.concatenate([fy, p["y"], path_y])
    span_x = float(np.nanmax(allx) - np.nanmin(allx)) + 1.0
    span_y = float(np.nanmax(ally) - np.nanmin(ally)) + 1.0
    # Whole-field panel: equal aspect unless the field is so long that it would be a sliver; then the
    # y axis is stretched and the title says by how much (the zoom panel is always equal-aspect).
    axes_w = 9.3  # in, approximate width of the map axes
    equal_h = axes_w * span_y / span_x
    equal_whole = equal_h >= 1.6
    whole_h = float(np.clip(equal_h, 1.6, 7.0)) if equal_whole else 2.6
    stretch = whole_h / equal_h
    fig = Figure(figsize=(11.0, whole_h + 5.6), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax_all, ax_zoom = fig.subplots(2, 1, height_ratios=[whole_h, 5.0])
    zx0, zx1, zy0, zy1, what = _zoom_window(path_x, path_y, p["t"], outages)

    for ax, zoom in ((ax_all, False), (ax_zoom, True)):
        scale = 28.0 if zoom else float(np.clip(4.0 * 2000.0 / max(fx.size, 1), 0.5, 4.0))
        # Draw only plants inside the window on the zoom panel (smaller, faster PNG).
        inside = ((fx >= zx0 - 1) & (fx <= zx1 + 1) & (fy >= zy0 - 1) & (fy <= zy1 + 1)) if zoom \
            else np.ones(fx.size, bool)
        for m, colour, label in ((~weed & inside, CROP_COLOUR, "rice (crop)"), (weed & inside, WEED_COLOUR, "weed")):
            if m.any():
                crop = colour == CROP_COLOUR
                ax.scatter(fx[m], fy[m], s=scale * hn[m] * (1.0 if crop else 2.5), c=colour,
                           marker="o" if crop else "^", lw=0, alpha=0.75 if zoom else 0.6, label=label, rasterized=True, zorder=1)
        if fix is not None:
            gx, gy, acc = fix
            if acc.any():
                ax.plot(gx[acc], gy[acc], ".", color=FIX_OK_COLOUR, ms=5 if zoom else 2, zorder=2,
                        label="GNSS fix (accepted)")
            if (~acc).any():
                ax.plot(gx[~acc], gy[~acc], "x", color=FIX_BAD_COLOUR, ms=7 if zoom else 4, mew=1.4, zorder=2,
                        label="GNSS fix (rejected)")
        for i, (t0, t1) in enumerate(outages):
            seg = (p["t"] >= t0) & (p["t"] <= t1)
            if seg.any():
                ax.plot(path_x[seg], path_y[seg], color=OUTAGE_COLOUR, lw=7 if zoom else 5, alpha=0.3,
                        solid_capstyle="round", zorder=3, label="path during GNSS outage" if i == 0 else None)
        if tx is not None:
            ax.plot(tx, ty, color=TRUTH_COLOUR, lw=1.2, zorder=4, label="true path")
        ax.plot(p["x"], p["y"], color=EST_COLOUR, lw=1.2, ls="--", zorder=4, label="EKF estimate")
        if zoom or equal_whole:
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
        ax.grid(True, alpha=0.3, lw=0.6)
    ax_all.set_title(_title(scenario, "Field map (whole field)" if equal_whole
                            else f"Field map (whole field, y scale stretched {stretch:.0f}x)"))
    ax_all.add_patch(Rectangle((zx0, zy0), zx1 - zx0, zy1 - zy0, fill=False, ec="#333333", lw=1.0, ls="--"))
    ax_zoom.set_xlim(zx0, zx1)
    ax_zoom.set_ylim(zy0, zy1)
    ax_zoom.set_aspect("equal", adjustable="box")
    ax_zoom.set_title(f"Zoom: {what} (dashed box above); marker size ~ plant height")
    handles, labels = ax_zoom.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(handles), 4), fontsize=8,
                   framealpha=0.9)
    return fig


def fig_spray_map(series: Mapping[str, Any], scenario: Mapping[str, Any]) -> Figure:
    """Top-down spray map: plant footprints (rice / weeds, sprayed ones filled) and the opened patches."""
    from matplotlib.collections import PolyCollection

    from agrinav.report.spray import boom_passes, plant_outcome, sprayed_patches
    from agrinav.spray.boom import BoomParams
    from agrinav.spray.discrimination import NO_WEED, VETO
    from agrinav.spray.geometry import overlaps

    quads = np.asarray(series.get("plant.quad", np.zeros((0, 4, 2))), float).reshape(-1, 4, 2)
    labels = np.asarray(series.get("plant.label", np.zeros(0)), float)
    if len(quads) == 0 or len(labels) != len(quads):
        raise MissingSeries("no plant footprints (the spraying path did not run)")
    _get(series, "spray.t")
    p = _group(series, "pose", ("x",))
    tx = _optional(series, "truth.x", p["t"].size)
    ty = _optional(series, "truth.y", p["t"].size)
    tyaw = _optional(series, "truth.yaw", p["t"].size)
    if tx is None or ty is None or tyaw is None:
        raise MissingSeries("truth pose")
    bp = dict(scenario.get("spray", {}).get("boom", {})) if isinstance(scenario.get("spray"), Mapping) else {}
    boom = BoomParams(**{k: v for k, v in bp.items() if k in BoomParams.__dataclass_fields__})
    patches = sprayed_patches(series, boom)
    hit = overlaps(quads, patches).any(axis=1) if len(patches) else np.zeros(len(quads), bool)
    rice, weed = labels == RICE, labels == WEED
    fig = Figure(figsize=(11.0, 4.8), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for m, colour, label in ((rice & ~hit, CROP_COLOUR, "rice footprint"), (rice & hit, "#ff00ff", "rice SPRAYED"),
                             (weed & ~hit, WEED_COLOUR, "weed, not sprayed"), (weed & hit, WEED_COLOUR, "weed, sprayed")):
        if m.any():
            ax.add_collection(PolyCollection(quads[m], closed=True, facecolors=colour if (m & hit).any() else "none",
                                             edgecolors=colour, alpha=0.55 if (m & hit).any() else 0.8, lw=0.8,
                                             label=f"{label} ({int(m.sum())})"))
    if len(patches):
        ax.add_collection(PolyCollection(patches, closed=True, facecolors="#1f77b4", edgecolors="none", alpha=0.25,
                                         label="sprayed ground"))
    under, met = boom_passes(series, quads, boom)
    if met is not None:  # why the weeds under the boom were not sprayed (spray.weed_outcomes)
        outcome = np.array([plant_outcome(row, bool(h)) for row, h in zip(met, hit)])
        centres = quads.mean(axis=1)
        other = ~np.isin(outcome, ["sprayed", VETO, NO_WEED])
        for name, marker, colour, label in ((VETO, "x", "#d62728", "weed closed by the rice veto"),
                                            (NO_WEED, "o", "#555555", "no weed detected over it"),
                                            (None, "^", "#555555", "not sprayed, other reason (weed_outcomes)")):
            m = weed & under & (other if name is None else outcome == name)
            if m.any():
                style = {"c": colour} if marker == "x" else {"facecolors": "none", "edgecolors": colour}
                ax.scatter(centres[m, 0], centres[m, 1], marker=marker, s=40, lw=1.2, zorder=5, **style,
                           label=f"{label} ({int(m.sum())})")
    ax.plot(tx, ty, color=TRUTH_COLOUR, lw=1.0, label="true path (base_link)")
    # the plants seen and 0.3 m of ground around them, at an equal aspect: the data limits are set and the
    # view autoscaled to them (fixing both limits made matplotlib override them, with a warning every run)
    ax.update_datalim([(float(np.min(quads[..., 0])) - 0.3, float(np.min(quads[..., 1])) - 0.3),
                       (float(np.max(quads[..., 0])) + 0.3, float(np.max(quads[..., 1])) + 0.3)])
    ax.margins(0.0)
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.grid(True, alpha=0.3, lw=0.6)
    ax.set_title(_title(scenario, f"Spray map: {int((rice & hit).sum())} rice plants sprayed, "
                                  f"{int((weed & hit).sum())} of {int(weed.sum())} weeds seen sprayed"))
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9, ncol=3)
    return fig


def save_png(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Render ``fig`` with Agg and write it as a 256-colour palette PNG (3-4x smaller than RGBA, same look).

    Plots use few flat colours, so an adaptive palette without dithering is visually lossless.
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    buf.seek(0)
    with Image.open(buf) as im:
        pal = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        pal.save(path, format="PNG", optimize=True, dpi=(dpi, dpi))
    return Path(path)


#: name -> drawing function, in report order.
FIGURES: dict[str, Callable[[Mapping[str, Any], Mapping[str, Any]], Figure]] = {
    "position": fig_position,
    "gnss_status": fig_gnss_status,
    "crop_rows": fig_crop_rows,
    "centerline": fig_centerline,
    "controller": fig_controller,
    "field_map": fig_field_map,
    "spray_map": fig_spray_map,
}


def make_figures(series: Mapping[str, Any], scenario: Mapping[str, Any] | None, out_dir: str | Path,
                 *, strict: bool = False) -> dict[str, Path]:
    """Write the run's PNG figures into ``out_dir``; returns ``{name: path}`` of those written.

    A figure whose required series are missing is skipped with a warning (the spray map of a run
    with ``detection.enabled: false``: an info line). Any other failure while
    drawing one figure is logged (with traceback) and that figure skipped, unless ``strict`` is True,
    in which case it is raised (tests).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario = scenario if isinstance(scenario, Mapping) else {}
    written: dict[str, Path] = {}
    for name, draw in FIGURES.items():
        try:
            fig = draw(series, scenario)
        except MissingSeries as e:
            # the spraying path switched off on purpose (detection.enabled: false) draws no spray map: no news
            off = name == "spray_map" and (scenario.get("detection") or {}).get("enabled") is False
            logger.log(logging.INFO if off else logging.WARNING, "figure %s skipped: %s", name, e)
            continue
        except Exception:
            if strict:
                raise
            logger.warning("figure %s skipped: drawing failed", name, exc_info=True)
            continue
        path = out / f"{name}.png"
        try:
            save_png(fig, path)
        except Exception:
            if strict:
                raise
            logger.warning("figure %s skipped: saving %s failed", name, path, exc_info=True)
            continue
        written[name] = path
    return written
