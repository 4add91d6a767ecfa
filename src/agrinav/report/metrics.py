"""Run metrics computed from a run's recorded series (see ``agrinav.simjob.Recorder``).

All functions are pure: they take the series dict of 1-D numpy arrays and the scenario, and return
plain floats. Definitions (also in docs/METRICS.md):

- localization error e(t) = |(x_est, y_est) - (x_true, y_true)| at each published pose;
  ``drift_at_outage_end_m`` = e at the end of the FIRST outage (interpolated at t = end);
  ``rmse_m`` over the whole run after ``warmup_s``; ``max_error_m`` likewise;
  ``nees_mean`` = mean over poses after warm-up of the 2-dof position NEES
  (dx, dy) P_xy^-1 (dx, dy)^T.
- rows: ``confidence_min`` over all row states after warm-up of the row tracker (first second);
  ``detection_rate`` = fraction of scans in which both rows were fitted by RANSAC.
- control: cross-track error = true lateral offset of base_link from the corridor centreline,
  after ``warmup_s`` (the vehicle may start displaced); RMS and max of |.|.
- gnss: ``outage_detected_s`` first time the monitor reports OUTAGE at or after the first outage
  start; ``reacquired_s`` first time it reports AVAILABLE at or after that outage's end.
"""

from __future__ import annotations

import math

import numpy as np

WARMUP_S = 10.0  # localization/control metrics ignore the first seconds (initial convergence)


def _after(t: np.ndarray, t0: float) -> np.ndarray:
    return t >= t0


def position_error(series: dict) -> np.ndarray:
    return np.hypot(series["pose.x"] - series["truth.x"], series["pose.y"] - series["truth.y"])


def nees_xy(series: dict) -> np.ndarray:
    """2-dof NEES of the position; uses var_x, var_y and cov_xy when recorded."""
    dx = series["pose.x"] - series["truth.x"]
    dy = series["pose.y"] - series["truth.y"]
    a, d = series["pose.var_x"], series["pose.var_y"]
    b = series.get("pose.cov_xy", np.zeros_like(a))
    det = a * d - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        return (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det


def _interp_at(t: np.ndarray, v: np.ndarray, t0: float) -> float:
    if len(t) == 0 or t0 < t[0] or t0 > t[-1]:
        return math.nan
    return float(np.interp(t0, t, v))


def localization_metrics(series: dict, scenario: dict, warmup_s: float = WARMUP_S) -> dict:
    t = series["pose.t"]
    err = position_error(series)
    m = _after(t, warmup_s)
    outages = scenario["gnss"]["outages"]
    drift = _interp_at(t, err, outages[0][1]) if outages else math.nan
    drifts = [_interp_at(t, err, end) for _s, end in outages]
    nees = nees_xy(series)[m]
    return {
        "drift_at_outage_end_m": drift,
        "drift_at_each_outage_end_m": drifts,
        "rmse_m": float(np.sqrt(np.mean(err[m] ** 2))) if m.any() else math.nan,
        "max_error_m": float(np.max(err[m])) if m.any() else math.nan,
        "max_error_all_m": float(np.max(err)) if len(err) else math.nan,
        "error_at_end_m": float(err[-1]) if len(err) else math.nan,
        "nees_mean": float(np.mean(nees)) if len(nees) else math.nan,
        "final_position_std_m": float(np.sqrt(series["pose.var_x"][-1] + series["pose.var_y"][-1]))
        if len(t) else math.nan,
        "warmup_s": warmup_s,
    }


def stop_reasons_text(stop_reasons: dict) -> str:
    """``safety.stop_reasons`` as one line: ``zero /cmd_vel commands by reason: rows lost 333, ...`` (they count
    commands, ten a second while stopped, not stops; "none" when there were none)."""
    items = ", ".join(f"{k.removeprefix('stop: ')} {n}" for k, n in stop_reasons.items())
    return f"zero /cmd_vel commands by reason: {items or 'none'}"


def row_state_sample(msg) -> dict:
    """One ``/crop_row_state`` as the ``rows.*`` series keys :func:`row_metrics` and the crop-row figure read
    (the simulator's recorder and ``agrinav replay-rows`` both take their samples from here)."""
    return {"rows.t": msg.header.stamp, "rows.left_d": msg.left.distance, "rows.right_d": msg.right.distance,
            "rows.confidence": msg.confidence, "rows.width": msg.row_width,
            "rows.left_detected": int(msg.left.detected), "rows.right_detected": int(msg.right.detected),
            "rows.lost": int(msg.lost)}


def row_metrics(series: dict, warmup_s: float = 1.0) -> dict:
    t = series["rows.t"]
    m = _after(t, warmup_s)
    both = (series["rows.left_detected"] > 0) & (series["rows.right_detected"] > 0)
    return {
        "confidence_min": float(np.min(series["rows.confidence"][m])) if m.any() else math.nan,
        "confidence_mean": float(np.mean(series["rows.confidence"][m])) if m.any() else math.nan,
        "detection_rate": float(np.mean(both)) if len(both) else math.nan,
        "lost_fraction": float(np.mean(series["rows.lost"][m] > 0)) if m.any() else math.nan,
        "width_mean_m": float(np.mean(series["rows.width"][m])) if m.any() else math.nan,
        "scans": int(len(t)),
    }


def control_metrics(series: dict, warmup_s: float = WARMUP_S) -> dict:
    t = series["cl.t"]
    m = _after(t, warmup_s)
    xte = series["cl.true_cross_track"][m]
    v = series["cmd.v"]
    tv = series["cmd.t"]
    mv = _after(tv, warmup_s)
    return {
        "cross_track_rms_m": float(np.sqrt(np.mean(xte**2))) if len(xte) else math.nan,
        "cross_track_max_m": float(np.max(np.abs(xte))) if len(xte) else math.nan,
        "lateral_offset_max_m": float(np.max(np.abs(series["cl.lateral_offset"][m]))) if m.any() else math.nan,
        "speed_mean_mps": float(np.mean(v[mv])) if mv.any() else math.nan,
        "stopped_fraction": float(np.mean(np.abs(v[mv]) < 1e-6)) if mv.any() else math.nan,
        "distance_travelled_m": float(series.get("truth.distance", np.array([math.nan]))[-1]),
        "stop_episodes": stop_episodes(v),
    }


def stop_episodes(cmd_v: np.ndarray) -> int:
    """Times the commanded speed went from moving to zero after the tractor first moved.

    Every such stop (rows lost, localization invalid, ...) is one a person would have to look at in the
    field: the users' "distance between interventions" is distance travelled / stop episodes. Waiting
    at the start for rows and a pose is not counted."""
    moving = np.abs(np.asarray(cmd_v, float)) > 1e-6
    if not moving.any():
        return 0
    m = moving[int(np.argmax(moving)):]
    return int(np.sum(m[:-1] & ~m[1:]))


def gnss_metrics(series: dict, scenario: dict) -> dict:
    t, st = series["gnss.t"], series["gnss.status"]
    outages = scenario["gnss"]["outages"]
    out = {"outage_detected_s": math.nan, "reacquired_s": math.nan, "detection_delay_s": math.nan,
           "reacquisition_delay_s": math.nan}
    if outages:
        start, end = outages[0]
        det = np.nonzero((t >= start) & (st == 2))[0]
        if len(det):
            out["outage_detected_s"] = float(t[det[0]])
            out["detection_delay_s"] = float(t[det[0]] - start)
        rea = np.nonzero((t >= end) & (st == 0))[0]
        if len(rea):
            out["reacquired_s"] = float(t[rea[0]])
            out["reacquisition_delay_s"] = float(t[rea[0]] - end)
    acc = series.get("fix.accepted")
    if acc is not None and len(acc):
        out["fixes_total"] = int(len(acc))
        out["fixes_rejected"] = int(np.sum(acc == 0))
    return out
