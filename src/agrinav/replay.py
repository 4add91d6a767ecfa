"""Replay a recorded bag through the unchanged localization node, with an optional programmed GNSS outage.

``replay_localization`` plays a bag (ROS 1 ``.bag`` or ROS 2 directory) through
:class:`agrinav.nodes.localization.LocalizationNode` (map datum = the first fix) on an in-process
executor in recorded time (:class:`agrinav.runtime.bag.BagPlayer`):

1. **Reference run**: every fix is offered to the EKF. Its fused track is the reference. (On
   robot_localization's ``test1.bag`` the GPS is metre-class SBAS, so the reference is itself only
   metre-class: what is measured is how far dead reckoning departs from what the same filter does
   with GNSS, not an absolute error.)
2. **Masked run** (``outage=(start_s, end_s)``, seconds after the first message's stamp): ``/fix``
   is dropped inside the interval; the same filter dead reckons on IMU + wheel odometry.
   ``drift_m`` = |masked position - reference position| at the end of the mask, beside the masked
   EKF's own position std there (1 sigma, semi-major axis) and their ratio.

IMU frames and yaw. The IMU is rotated into base_link (``imu_mount``, the base_link -> imu frame
rotation; :func:`agrinav.runtime.bag.imu_to_base`). An AHRS yaw is often magnetic (or simply not
ENU-referenced), so before fusing, its agreement with the GPS track direction is checked:
``delta = psi_track - psi_imu`` over pairs of fixes ``heading_pair_fixes`` apart that are at least
``heading_min_baseline_m`` apart (psi_track = atan2(dn, de); psi_imu interpolated at the pair's mid
time), summarised by its circular median per 50 s and over the first ``yaw_calibration_m`` metres
of GPS track. ``yaw_mode`` then chooses:

* ``absolute``: fuse the IMU yaw as it is (wrong whenever delta is not ~0);
* ``offset``: add the constant delta estimated over the first ``yaw_calibration_m`` of track to every
  IMU yaw (a non-causal calibration from the start of the run) and fuse it;
* ``rate`` (default): fuse only the gyro yaw rate; the heading is initialised once, from the first
  IMU yaw plus that same offset, and afterwards comes from the gyro (plus GNSS while it lasts).

Everything measured is in ``metrics.json``; ``tracks.png`` shows both tracks with the fixes.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agrinav import config
from agrinav.geo import LocalFrame
from agrinav.machine import machine_description
from agrinav.msgs import Imu, Quaternion, topics, yaw_from_quaternion
from agrinav.navigation.gnss import GnssMonitorParams
from agrinav.navigation.localization import LocalizationParams
from agrinav.nodes.localization import LocalizationNode
from agrinav.runtime.bag import HUSKY_IMU_MOUNT, BagPlayer, bag_path as _bag_path, check_mapping, imu_to_base, \
    quat_multiply
from agrinav.runtime.executor import Executor

log = logging.getLogger("agrinav.replay")

# robot_localization's test1.bag (Clearpath Husky) -> our topics
HUSKY_TOPIC_MAP = {"/imu/data": topics.IMU, "/husky_velocity_controller/odom": topics.ODOM, "/fix": topics.FIX}
#: the topics the localization node reads, under our own names (a bag of ``agrinav sim --record``)
OWN_TOPIC_MAP = {topics.IMU: topics.IMU, topics.ODOM: topics.ODOM, topics.FIX: topics.FIX}
IDENTITY_MOUNT = (0.0, 0.0, 0.0, 1.0)


def default_topic_map(bag_topics) -> tuple[dict[str, str], str]:
    """The topic map to use when none is given, from the bag's topic names: ``(map, kind)``.

    A bag with our own ``/imu`` or ``/odom`` (``agrinav sim --record``, or a graph already remapped to
    our names) plays under its own names (kind ``"own"``); otherwise the robot_localization Husky map
    (kind ``"husky"``)."""
    names = set(bag_topics)
    if names & {topics.IMU, topics.ODOM} and not names & (set(HUSKY_TOPIC_MAP) - {topics.FIX}):
        return dict(OWN_TOPIC_MAP), "own"
    return dict(HUSKY_TOPIC_MAP), "husky"


#: the topics LocalizationNode reads: the only destinations a replay's topic map may have
NODE_TOPICS = (topics.IMU, topics.ODOM, topics.FIX)


def check_topic_map(topic_map: dict[str, str], bag_topics) -> list[str]:
    """Mapped bag topics that the bag does not hold; ConfigError if it holds none of them, or if the map
    cannot play (:func:`agrinav.runtime.bag.check_mapping`: a destination other than /imu, /odom, /fix, two
    bag topics onto one of ours, a bag topic whose type is not what our topic carries). ``bag_topics``:
    bag topic names, or :meth:`BagPlayer.topics` (names -> (type, count)) to check the types too."""
    names = sorted(bag_topics)
    check_mapping(topic_map, bag_topics if isinstance(bag_topics, dict) else {}, "--topic-map",
                  {t: topics.TOPICS[t] for t in NODE_TOPICS})
    missing = [src for src in topic_map if src not in bag_topics]
    if len(missing) == len(topic_map):
        raise config.ConfigError("topic_map", f"none of the mapped topics ({', '.join(topic_map)}) is in the bag; "
                                              f"its topics: {', '.join(names) or 'none'}. agrinav replay runs the "
                                              f"localization on a bag's IMU, wheel odometry and GNSS: map them with "
                                              f"--topic-map BAG_TOPIC=OUR_TOPIC (our topics: /imu, /odom, /fix)")
    return missing
YAW_MODES = ("absolute", "offset", "rate")


@dataclass
class ReplayParams:
    """Parameters of a localization replay (``--set`` keys; the nested ones are the node's own)."""

    yaw_mode: str = "rate"  # "absolute" | "offset" | "rate": how the IMU yaw is used (module docstring)
    yaw_calibration_m: float = 30.0  # GPS track length (m) from the start over which the yaw offset is estimated
    heading_pair_fixes: int = 5  # track direction from fixes this many apart (5 at 2.5 Hz = 2 s)
    heading_min_baseline_m: float = 1.5  # ... only where they are at least this far apart (m)
    imu_mount: tuple[float, float, float, float] = HUSKY_IMU_MOUNT  # base_link -> imu frame rotation (x, y, z, w)
    fix_period_from_bag: bool = True  # set gnss_monitor.nominal_period_s to the bag's median fix interval
    #                                   unless it is given explicitly
    localization: LocalizationParams = field(default_factory=LocalizationParams)
    gnss_monitor: GnssMonitorParams = field(default_factory=GnssMonitorParams)

    def validate(self) -> None:
        config.check(self.yaw_mode in YAW_MODES, "yaw_mode", f"must be one of {', '.join(YAW_MODES)}")
        config.check(self.localization.imu_yaw_mode == "absolute", "localization.imu_yaw_mode",
                     "replay sets the IMU yaw's use with yaw_mode (rate, offset or absolute)")
        config.check(self.yaw_calibration_m > 0, "yaw_calibration_m", "must be > 0")
        config.check(self.heading_pair_fixes >= 1, "heading_pair_fixes", "must be >= 1")
        config.check(self.heading_min_baseline_m > 0, "heading_min_baseline_m", "must be > 0")
        n = math.sqrt(sum(v * v for v in self.imu_mount))
        config.check(abs(n - 1.0) < 1e-3, "imu_mount", f"must be a unit quaternion (x, y, z, w), norm is {n:.4f}")


def load_params(overrides: list[str] | dict[str, Any] | None = None) -> tuple[ReplayParams, set[str]]:
    """ReplayParams from ``key=value`` strings (or a {dotted key: value} dict); returns (params, keys given)."""
    data: dict = {}
    if isinstance(overrides, dict):
        items = [(k.split("."), v) for k, v in overrides.items()]
    else:
        items = [config.parse_override(s) for s in overrides or []]
    for path, value in items:
        node = data
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise config.ConfigError(".".join(path), f"{part!r} is not a mapping")
        node[path[-1]] = value
    return config.from_dict(ReplayParams, data), {".".join(p) for p, _ in items}


# ====================================================================== helpers (pure)


def circular_median(a) -> float:
    """Median of angles about their circular mean (rad, in (-pi, pi]); NaN for none."""
    a = np.asarray(a, float)
    if a.size == 0:
        return math.nan
    m = math.atan2(np.mean(np.sin(a)), np.mean(np.cos(a)))
    return float(np.angle(np.exp(1j * (m + np.median(np.angle(np.exp(1j * (a - m))))))))


def heading_vs_track(t_fix, en, t_yaw, yaw, pair: int = 5, min_baseline_m: float = 1.5):
    """delta = psi_track - psi (wrapped) for fix pairs ``pair`` apart at least ``min_baseline_m`` apart.

    Returns (t_mid, delta, s_mid): the pairs' mid times, the differences, and the GPS path length
    at the pair's start (m). ``yaw`` is unwrapped before it is interpolated at t_mid.
    """
    t_fix, en = np.asarray(t_fix, float), np.asarray(en, float).reshape(-1, 2)
    if len(t_fix) <= pair or len(t_yaw) < 2:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    d = en[pair:] - en[:-pair]
    base = np.hypot(d[:, 0], d[:, 1])
    tmid = 0.5 * (t_fix[pair:] + t_fix[:-pair])
    path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(en, axis=0).T))])[:-pair]
    ok = base >= min_baseline_m
    trk = np.arctan2(d[:, 1], d[:, 0])
    y = np.interp(tmid, t_yaw, np.unwrap(np.asarray(yaw, float)))
    delta = np.angle(np.exp(1j * (trk - y)))
    return tmid[ok], delta[ok], path[ok]


def _segments(t, delta, width_s: float = 50.0) -> list[dict]:
    out = []
    if len(t) == 0:
        return out
    for a in np.arange(0.0, float(np.max(t)) + width_s, width_s):
        s = (t >= a) & (t < a + width_s)
        if s.sum() >= 3:
            out.append({"t_start_s": float(a), "t_end_s": float(a + width_s), "pairs": int(s.sum()),
                        "median_deg": math.degrees(circular_median(delta[s]))})
    return out


def rotate_yaw(q: Quaternion, dpsi: float) -> Quaternion:
    """q rotated by dpsi about the world z axis: Rz(dpsi) * q."""
    r = quat_multiply((0.0, 0.0, math.sin(dpsi / 2), math.cos(dpsi / 2)), (q.x, q.y, q.z, q.w))
    return Quaternion(*r)


def _sha256(path: Path) -> str | None:
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ====================================================================== runs


def calibrate_yaw(bag_path, topic_map: dict[str, str], p: ReplayParams,
                  outage: tuple[float, float] | None = None, probe_s: float = 2.0) -> dict:
    """Pre-pass over /imu and /fix: IMU yaw (in base_link) vs GPS track direction, and the fix interval.

    Also how many /fix messages there are (``fix_messages``), their time span (``fix_span_s``, seconds
    after the first message, None without fixes), the played time (``duration_s``) and, with ``outage``,
    how many of the fixes fall inside it (``fixes_in_outage``: what ``--mask-fix`` would drop). Its time
    base is the run's: t0 from every mapped topic (an /odom that starts before /imu and /fix moves it),
    so that an outage window means the same seconds here and in :func:`run_localization`."""
    imu_tf = imu_to_base(p.imu_mount)
    ex = Executor()
    yaws: list[tuple[float, float]] = []
    fixes: list[tuple[float, float, float, float]] = []
    acc: list[tuple[float, float, float]] = []
    tilt: list[tuple[float, float]] = []

    def on_imu(m: Imu) -> None:
        a = m.linear_acceleration
        acc.append((a.x, a.y, a.z))
        if m.orientation_covariance[0] != -1.0:
            yaws.append((m.header.stamp, yaw_from_quaternion(m.orientation)))
            q = m.orientation
            tilt.append((math.atan2(2 * (q.w * q.x + q.y * q.z), 1 - 2 * (q.x * q.x + q.y * q.y)),
                         math.asin(max(-1.0, min(1.0, 2 * (q.w * q.y - q.z * q.x))))))

    ex.tap(topics.IMU, on_imu)
    ex.tap(topics.FIX, lambda m: fixes.append((m.header.stamp, m.latitude, m.longitude, float(m.status))))
    tm = {k: v for k, v in topic_map.items() if v in (topics.IMU, topics.FIX)}
    probe = BagPlayer(bag_path, topic_map, end_s=probe_s)  # the run's t0: its first second, every mapped topic
    probe.run(Executor())
    player = BagPlayer(bag_path, tm, t0=probe.t0)
    player.transform(topics.IMU, imu_tf)
    player.run(ex)
    fx = np.array([f for f in fixes if f[3] >= 0 and math.isfinite(f[1]) and math.isfinite(f[2])], float)
    out: dict[str, Any] = {"imu_samples_with_yaw": len(yaws), "fixes": int(len(fx)), "offset_rad": math.nan,
                           "fix_messages": len(fixes), "duration_s": ex.now(),
                           "fix_span_s": [fixes[0][0], fixes[-1][0]] if fixes else None}
    if outage is not None:
        out["fixes_in_outage"] = sum(1 for f in fixes if outage[0] <= f[0] < outage[1])
    # mounting check: in base_link a level vehicle reads gravity on +z and roll, pitch ~ 0
    out["mounting_check"] = {
        "mean_acceleration_base_mps2": np.mean(acc, axis=0).tolist() if acc else None,
        "mean_roll_pitch_deg": np.degrees(np.mean(tilt, axis=0)).tolist() if tilt else None}
    if len(fx) < 2:
        out["fix_period_s"] = math.nan
        return out
    out["fix_period_s"] = float(np.median(np.diff(fx[:, 0])))
    if len(yaws) < 2:
        return out
    frame = LocalFrame(fx[0, 1], fx[0, 2])
    en = np.array([frame.to_enu(a, b)[:2] for a, b in fx[:, 1:3]])
    y = np.array(yaws)
    tmid, delta, path = heading_vs_track(fx[:, 0], en, y[:, 0], y[:, 1], p.heading_pair_fixes, p.heading_min_baseline_m)
    first = path <= p.yaw_calibration_m
    out.update({
        "offset_rad": circular_median(delta[first]) if first.any() else math.nan,
        "calibration_pairs": int(first.sum()),
        "calibration_end_s": float(tmid[first].max()) if first.any() else math.nan,
        "imu_yaw_minus_track_deg_median_all": math.degrees(circular_median(delta)),
        "imu_yaw_vs_track_by_50s": _segments(tmid, delta),
    })
    return out


def _imu_yaw_hook(p: ReplayParams, offset: float):
    mount = imu_to_base(p.imu_mount)
    state = {"first": True}

    def hook(m: Imu) -> Imu:
        b = mount(m)
        if p.yaw_mode == "absolute" or b.orientation_covariance[0] == -1.0:
            return b
        b.orientation = rotate_yaw(b.orientation, offset)
        if p.yaw_mode == "rate":
            if state["first"]:  # the heading is initialised once from the offset-corrected AHRS yaw
                state["first"] = False
            else:
                b.orientation_covariance = b.orientation_covariance.copy()
                b.orientation_covariance[0] = -1.0
        return b

    return hook


def run_localization(bag_path, topic_map: dict[str, str], p: ReplayParams, offset: float,
                     outage: tuple[float, float] | None = None, frame: LocalFrame | None = None) -> dict:
    """One replay through LocalizationNode; returns the series, the node and the player's stats."""
    ex = Executor()
    node = LocalizationNode(p.localization, p.gnss_monitor, frame)
    ex.add_node(node)
    pose: list[tuple] = []

    def on_pose(m) -> None:
        c = m.pose.covariance
        pp = m.pose.pose
        pose.append((m.header.stamp, pp.position.x, pp.position.y, yaw_from_quaternion(pp.orientation),
                     c[0], c[7], c[1]))

    status: list[tuple[float, int]] = []
    ex.tap(topics.LOCALIZATION_POSE, on_pose)
    ex.tap(topics.GNSS_STATUS, lambda m: status.append((m.header.stamp, m.status)))
    player = BagPlayer(bag_path, topic_map)
    player.transform(topics.IMU, _imu_yaw_hook(p, offset if math.isfinite(offset) else 0.0))
    if outage is not None:
        player.mask(topics.FIX, [outage])
    wall0 = time.perf_counter()
    player.run(ex)
    wall = time.perf_counter() - wall0
    P = np.array(pose, float).reshape(-1, 7)
    fixes = np.array(node.fix_log, float).reshape(-1, 4)
    return {"pose": P, "fix": fixes, "status": np.array(status, float).reshape(-1, 2), "node": node,
            "stats": player.stats, "wall_s": wall, "duration_s": ex.now(), "t0": player.t0,
            "messages": dict(ex.message_counts)}


def _std_major(var_x, var_y, cov_xy):
    return np.sqrt(np.maximum(0.5 * (var_x + var_y) + np.sqrt(0.25 * (var_x - var_y) ** 2 + cov_xy**2), 0.0))


def _fix_summary(run: dict) -> dict:
    node: LocalizationNode = run["node"]
    f = run["fix"]
    ekf = node.ekf
    return {"offered": int(len(f)), "accepted": int(f[:, 3].sum()) if len(f) else 0,
            "rejected": int(len(f) - f[:, 3].sum()) if len(f) else 0,
            "accepted_fraction": float(f[:, 3].mean()) if len(f) else math.nan,
            "ekf_rejected": dict(ekf.rejected), "ekf_accepted": dict(ekf.accepted),
            "position_resets": node.bridge.position_resets,
            "final_odom_scale": ekf.odom_scale}  # k = ground / wheel speed at the end (1 in the 6-state model)


def _fix_residuals(run: dict) -> dict:
    """Distance between each accepted fix and the fused position at its stamp (how well they agree)."""
    P, f = run["pose"], run["fix"]
    acc = f[f[:, 3] > 0] if len(f) else f
    if len(acc) == 0 or len(P) < 2:
        return {"rms_m": math.nan, "median_m": math.nan, "p95_m": math.nan}
    x, y = np.interp(acc[:, 0], P[:, 0], P[:, 1]), np.interp(acc[:, 0], P[:, 0], P[:, 2])
    r = np.hypot(acc[:, 1] - x, acc[:, 2] - y)
    return {"rms_m": float(np.sqrt(np.mean(r**2))), "median_m": float(np.median(r)),
            "p95_m": float(np.percentile(r, 95))}


def _heading_check(run: dict, p: ReplayParams) -> dict:
    P, f = run["pose"], run["fix"]
    if len(f) <= p.heading_pair_fixes or len(P) < 2:
        return {}
    tmid, delta, _ = heading_vs_track(f[:, 0], f[:, 1:3], P[:, 0], P[:, 3], p.heading_pair_fixes,
                                      p.heading_min_baseline_m)
    return {"pairs": int(len(delta)), "median_deg": math.degrees(circular_median(delta)),
            "median_abs_deg": float(np.degrees(np.median(np.abs(delta)))) if len(delta) else math.nan,
            "by_50s": _segments(tmid, delta)}


def outage_metrics(ref: dict, masked: dict, outage: tuple[float, float]) -> dict:
    """Drift of the masked run against the reference track at the end of the mask, and around it."""
    a, b = outage
    R, M = ref["pose"], masked["pose"]
    i = int(np.searchsorted(M[:, 0], b, side="right")) - 1
    if i < 0:
        return {"drift_m": math.nan}
    te = M[i, 0]
    rx, ry = np.interp(te, R[:, 0], R[:, 1]), np.interp(te, R[:, 0], R[:, 2])
    drift = float(math.hypot(M[i, 1] - rx, M[i, 2] - ry))
    std = float(_std_major(M[i, 4], M[i, 5], M[i, 6]))
    j = int(np.searchsorted(R[:, 0], te, side="right")) - 1
    ref_std = float(_std_major(R[j, 4], R[j, 5], R[j, 6]))
    inside = (M[:, 0] >= a) & (M[:, 0] <= te)
    d_in = np.hypot(M[inside, 1] - np.interp(M[inside, 0], R[:, 0], R[:, 1]),
                    M[inside, 2] - np.interp(M[inside, 0], R[:, 0], R[:, 2]))
    rin = (R[:, 0] >= a) & (R[:, 0] <= te)
    dist = float(np.sum(np.hypot(np.diff(R[rin, 1]), np.diff(R[rin, 2])))) if rin.sum() > 1 else 0.0
    yaw_err = float(np.degrees(abs(np.angle(np.exp(1j * (M[i, 3] - np.interp(te, R[:, 0], np.unwrap(R[:, 3]))))))))
    f = masked["fix"]
    after = f[(f[:, 0] > b) & (f[:, 3] > 0)] if len(f) else f
    reacq = float(after[0, 0] - b) if len(after) else math.nan
    rej_after = int(np.sum((f[:, 0] > b) & (f[:, 3] == 0) & (f[:, 0] <= (after[0, 0] if len(after) else math.inf))))

    def deviation_at(t: float) -> float:
        if t > M[-1, 0] or t > R[-1, 0]:
            return math.nan
        return float(math.hypot(np.interp(t, M[:, 0], M[:, 1]) - np.interp(t, R[:, 0], R[:, 1]),
                                np.interp(t, M[:, 0], M[:, 2]) - np.interp(t, R[:, 0], R[:, 2])))
    return {
        "start_s": a, "end_s": b, "duration_s": b - a, "distance_m": dist,
        "fixes_masked": int(masked["stats"]["masked"].get(topics.FIX, 0)),
        "drift_m": drift, "drift_percent_of_distance": 100.0 * drift / dist if dist > 0 else math.nan,
        "max_drift_m": float(d_in.max()) if d_in.size else math.nan,
        "heading_error_deg": yaw_err,
        "ekf_position_std_m": std, "drift_over_std": drift / std if std > 0 else math.nan,
        "reference_position_std_m": ref_std,
        "reacquired_after_s": reacq, "fixes_rejected_before_reacquisition": rej_after,
        "deviation_10s_after_m": deviation_at(te + 10.0), "deviation_30s_after_m": deviation_at(te + 30.0),
    }


def replay_localization(bag_path, out_dir=None, outage: tuple[float, float] | None = None,
                        imu_to_base: tuple[float, float, float, float] | None = None,
                        topic_map: dict[str, str] | None = None,
                        params: ReplayParams | list[str] | dict[str, Any] | None = None,
                        plot: bool = True, command: str = "") -> dict:
    """Replay ``bag_path`` through LocalizationNode; with ``outage`` also a run with /fix masked.

    Args:
        bag_path: ROS 1 ``.bag`` file or ROS 2 bag directory.
        out_dir: where ``metrics.json`` and ``tracks.png`` go (None: nothing written).
        outage: (start_s, end_s) seconds after the first message's stamp during which /fix is dropped.
        imu_to_base: base_link -> IMU frame rotation (x, y, z, w); default ``params.imu_mount`` (the Husky's).
        topic_map: bag topic -> our topic (default :func:`default_topic_map`: our own names if the bag
            has them, with an identity IMU mount unless ``imu_to_base`` / ``imu_mount`` is given;
            otherwise :data:`HUSKY_TOPIC_MAP`).
        params: :class:`ReplayParams`, or overrides ("localization.gnss_std_m=0.8", ...) as a list of
            ``key=value`` strings or a {dotted key: value} dict.
    Returns the metrics dict (also written to ``out_dir/metrics.json``; ``out_dir`` is checked before
    anything plays: ConfigError when a file stands there).
    """
    bag_path = _bag_path(bag_path)
    if out_dir is not None:
        config.check_out_folder(out_dir)
    given: set[str] = set()
    if isinstance(params, ReplayParams):
        p = copy.deepcopy(params)  # the caller's object stays as it was
        config.validate(p)
    else:
        p, given = load_params(params)
    if imu_to_base is not None:
        p.imu_mount = tuple(float(v) for v in imu_to_base)  # type: ignore[assignment]
        config.validate(p)
    bag_topics = BagPlayer(bag_path).topics()
    if topic_map:
        tm = dict(topic_map)
    else:
        tm, kind = default_topic_map(bag_topics)
        if (kind == "own" and imu_to_base is None and "imu_mount" not in given
                and tuple(p.imu_mount) == tuple(ReplayParams().imu_mount)):
            p.imu_mount = IDENTITY_MOUNT  # type: ignore[assignment]  # our IMU frame coincides with base_link
        log.info("no --topic-map: the bag has %s topics, playing %s%s", "our own" if kind == "own" else "no own",
                 ", ".join(f"{k}={v}" for k, v in tm.items()),
                 " with an identity IMU mount" if p.imu_mount == IDENTITY_MOUNT else "")
    missing = check_topic_map(tm, bag_topics)
    if missing:
        log.warning("mapped topic(s) %s not in the bag (its topics: %s)", ", ".join(missing), ", ".join(sorted(bag_topics)))
    unfed = [t for t in NODE_TOPICS if t not in tm.values()]  # (a mapped topic the bag lacks: warned above)
    if unfed:
        log.warning("nothing is mapped onto %s (topic map: %s): the localization node runs without it",
                    ", ".join(unfed), ", ".join(f"{k}={v}" for k, v in tm.items()))
    if outage is not None:
        a, b = float(outage[0]), float(outage[1])
        config.check(math.isfinite(a) and math.isfinite(b) and b > a >= 0, "outage", "need 0 <= start < end (s)")
        outage = (a, b)

    cal = calibrate_yaw(bag_path, tm, p, outage)
    if outage is not None and cal["fixes_in_outage"] == 0:
        n, span = cal["fix_messages"], cal["fix_span_s"]
        where = (f"the bag's {n} fixes lie {span[0]:.1f}-{span[1]:.1f} s after its first message, none inside it"
                 if n else "the bag plays no /fix")
        raise config.ConfigError("--mask-fix", f"{a:g}:{b:g} removes no fix: {where} (it lasts "
                                               f"{cal['duration_s']:.1f} s), so no outage would be measured")
    if (p.fix_period_from_bag and "gnss_monitor.nominal_period_s" not in given and math.isfinite(cal["fix_period_s"])
            and cal["fix_period_s"] > 0):
        mp = p.gnss_monitor
        mp.nominal_period_s = min(cal["fix_period_s"], mp.switch_s / mp.degraded_after_periods)
        mp.validate()
    offset = cal["offset_rad"] if p.yaw_mode != "absolute" else 0.0
    if p.yaw_mode != "absolute" and not math.isfinite(offset):
        log.warning("yaw offset could not be estimated (too little GPS track): using 0")
        offset = 0.0

    ref = run_localization(bag_path, tm, p, offset)
    metrics: dict[str, Any] = {
        "bag": {"path": str(bag_path), "sha256": _sha256(bag_path), "duration_s": ref["duration_s"],
                "t0_unix_s": ref["t0"], "topic_map": tm, "delivered": ref["messages"],
                "player": _json_safe(ref["stats"])},
        "params": config.to_dict(p),
        "yaw": {"mode": p.yaw_mode, "offset_deg": math.degrees(offset), "calibration": cal,
                "fused_heading_vs_track": _heading_check(ref, p)},
        "reference": {**_fix_summary(ref), "fix_residual": _fix_residuals(ref),
                      "final_position_std_m": float(_std_major(*ref["pose"][-1, 4:7])) if len(ref["pose"]) else None,
                      "wall_s": ref["wall_s"],
                      "real_time_factor": ref["duration_s"] / ref["wall_s"] if ref["wall_s"] > 0 else None},
        "machine": machine_description(),
        "command": command,
    }
    masked = None
    if outage is not None:
        masked = run_localization(bag_path, tm, p, offset, outage, frame=ref["node"].frame)
        metrics["masked"] = {**_fix_summary(masked), "wall_s": masked["wall_s"]}
        metrics["outage"] = outage_metrics(ref, masked, outage)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if plot:
            metrics["figure"] = str(out / "tracks.png")
            plot_tracks(ref, masked, outage, out / "tracks.png", p)
        (out / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2, sort_keys=True) + "\n")
    return metrics


def _json_safe(o):
    if isinstance(o, dict):
        return {str(k): _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def plot_tracks(ref: dict, masked: dict | None, outage, path: Path, p: ReplayParams) -> None:
    """Both fused tracks with the fixes (left) and, with an outage, the drift and the EKF's std (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = 2 if masked is not None else 1
    fig, axes = plt.subplots(1, ncols, figsize=(6.5 * ncols, 7.0), squeeze=False)
    ax = axes[0][0]
    f = ref["fix"]
    if len(f):
        acc = f[:, 3] > 0
        ax.scatter(f[acc, 1], f[acc, 2], s=6, c="0.6", label="GPS fixes (SBAS, fused)")
        if (~acc).any():
            ax.scatter(f[~acc, 1], f[~acc, 2], s=18, marker="x", c="red", label="fixes rejected (reference run)")
    R = ref["pose"]
    ax.plot(R[:, 1], R[:, 2], c="tab:blue", lw=1.2, label="fused, all fixes (reference)")
    if masked is not None:
        M = masked["pose"]
        a, b = outage
        ax.plot(M[:, 1], M[:, 2], c="tab:orange", lw=1.0, ls="--", label="fused, /fix masked")
        inside = (M[:, 0] >= a) & (M[:, 0] <= b)
        ax.plot(M[inside, 1], M[inside, 2], c="tab:red", lw=2.0, label=f"dead reckoning {a:.0f}-{b:.0f} s")
        if len(f):
            fin = (f[:, 0] >= a) & (f[:, 0] < b)
            ax.scatter(f[fin, 1], f[fin, 2], s=10, facecolors="none", edgecolors="k", lw=0.5,
                       label="fixes masked")
        i = int(np.searchsorted(M[:, 0], b, side="right")) - 1
        if i >= 0:
            ax.plot(M[i, 1], M[i, 2], "o", c="tab:red", ms=7)
            ax.plot(np.interp(M[i, 0], R[:, 0], R[:, 1]), np.interp(M[i, 0], R[:, 0], R[:, 2]), "o", c="tab:blue", ms=7)
    ax.plot(R[0, 1], R[0, 2], "k^", ms=8, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"Replay: fused tracks (yaw mode '{p.yaw_mode}')")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    if masked is not None:
        ax2 = axes[0][1]
        M = masked["pose"]
        rx, ry = np.interp(M[:, 0], R[:, 0], R[:, 1]), np.interp(M[:, 0], R[:, 0], R[:, 2])
        ax2.plot(M[:, 0], np.hypot(M[:, 1] - rx, M[:, 2] - ry), c="tab:red", label="|masked - reference| (m)")
        ax2.plot(M[:, 0], _std_major(M[:, 4], M[:, 5], M[:, 6]), c="tab:orange", ls="--",
                 label="masked EKF position std, 1 sigma (m)")
        ax2.plot(R[:, 0], _std_major(R[:, 4], R[:, 5], R[:, 6]), c="tab:blue", ls=":",
                 label="reference EKF position std, 1 sigma (m)")
        ax2.axvspan(outage[0], outage[1], color="0.85", label="/fix masked")
        lo, hi = outage[0] - 30.0, outage[1] + 60.0  # around the outage (the initial std is 100 m)
        win = (M[:, 0] >= lo) & (M[:, 0] <= hi)
        if win.any():
            top = max(float(np.max(np.hypot(M[win, 1] - rx[win], M[win, 2] - ry[win]))),
                      float(np.max(_std_major(M[win, 4], M[win, 5], M[win, 6]))))
            ax2.set_xlim(lo, hi)
            ax2.set_ylim(0.0, 1.15 * top + 0.1)
        ax2.set_xlabel("time since the first message (s)")
        ax2.set_ylabel("m")
        ax2.set_title("Drift against the reference track")
        ax2.legend(fontsize=7)
        ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ====================================================================== CLI


def _parse_interval(s: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in s.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END in seconds, got {s!r}") from None
    if not (b > a >= 0):
        raise argparse.ArgumentTypeError(f"need 0 <= START < END, got {s!r}")
    return a, b


def _parse_mapping(s: str) -> tuple[str, str]:
    """``SRC=DST`` or ROS's ``SRC:=DST`` (bag topic -> our topic)."""
    sep = ":=" if ":=" in s else "="
    if sep not in s:
        raise argparse.ArgumentTypeError(f"expected SRC=DST (or SRC:=DST), got {s!r}")
    a, b = (v.strip() for v in s.split(sep, 1))
    if not a or not b:
        raise argparse.ArgumentTypeError(f"expected SRC=DST (or SRC:=DST), got {s!r}")
    return a, b


def _parse_quat(s: str) -> tuple[float, float, float, float]:
    if s.lower() in ("none", "identity"):
        return (0.0, 0.0, 0.0, 1.0)
    try:
        q = tuple(float(v) for v in s.split(","))
    except ValueError:
        q = ()
    if len(q) != 4:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z,W or 'identity', got {s!r}")
    return q  # type: ignore[return-value]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``replay`` subcommand to the top-level CLI's ``add_subparsers()`` object."""
    p = subparsers.add_parser(
        "replay", help="replay a recorded bag through the localization EKF (optionally masking /fix)",
        description="Replay a ROS 1 (.bag) or ROS 2 (directory) bag through the unchanged localization node "
        "(CVTR EKF + GNSS outage bridge) in recorded time. The first run offers every fix (the reference); "
        "with --mask-fix a second run drops /fix inside START:END seconds after the first message and the "
        "drift of its dead reckoning against the reference is measured. Writes metrics.json and tracks.png "
        "under --out. The defaults fit robot_localization's test1.bag (Clearpath Husky); see docs/REPLAY.md.",
        epilog="Examples:\n"
        "  agrinav replay $AGRINAV_DATA_DIR/robot_localization_bags/test1.bag --mask-fix 170:230\n"
        "  agrinav replay my_run/ --topic-map /gps/fix=/fix --topic-map /imu/data=/imu \\\n"
        "      --topic-map /wheel/odom=/odom --imu-to-base identity --set yaw_mode=absolute\n"
        "Topics our node reads: /imu (sensor_msgs/Imu), /odom (nav_msgs/Odometry, twist in base_link), "
        "/fix (sensor_msgs/NavSatFix).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="ROS 1 .bag file or ROS 2 bag directory (sqlite3 or mcap)")
    p.add_argument("--mask-fix", type=_parse_interval, default=None, metavar="START:END",
                   help="drop /fix from START to END seconds after the first message (a programmed GNSS outage)")
    p.add_argument("--out", default=None, help="output directory (default: out/replay_<bag name>)")
    p.add_argument("--topic-map", type=_parse_mapping, action="append", default=None, metavar="SRC=DST",
                   help="bag topic -> our topic, SRC=DST or SRC:=DST (repeatable). Without it: a bag holding our "
                   "own /imu or /odom (agrinav sim --record) plays under its own names with an identity IMU "
                   "mount; any other bag gets robot_localization's Husky map "
                   + ", ".join(f"{k}={v}" for k, v in HUSKY_TOPIC_MAP.items()))
    p.add_argument("--imu-to-base", type=_parse_quat, default=None, metavar="X,Y,Z,W",
                   help="rotation of the IMU frame in base_link (default: identity for a bag with our own topics played "
                   "without --topic-map, else the Husky's 0.5,-0.5,-0.5,0.5; "
                   "'identity' if the IMU is already in base_link)")
    p.add_argument("--yaw-mode", choices=YAW_MODES, default=None,
                   help="how the IMU yaw is used: absolute (as is), offset (corrected by the constant offset to the "
                   "GPS track over the first metres), rate (gyro rate only; default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a replay parameter, e.g. localization.gnss_std_m=0.8, "
                   "gnss_monitor.switch_s=3, yaw_calibration_m=50 (repeatable; values are YAML)")
    p.add_argument("--no-plot", action="store_true", help="write metrics.json only")
    p.set_defaults(func=cmd_replay)
    return p


def cmd_replay(args) -> int:
    import shlex
    import sys

    overrides = list(args.overrides)
    if args.yaw_mode:
        overrides.append(f"yaw_mode={args.yaw_mode}")
    bag = _bag_path(args.bag)
    if not bag.exists():
        print(f"agrinav replay: error: {bag}: no such file or directory", file=sys.stderr)
        return 2
    out = args.out or f"out/replay_{bag.stem}"
    tm = dict(args.topic_map) if args.topic_map else None
    m = replay_localization(bag, out, args.mask_fix, args.imu_to_base, tm, overrides, plot=not args.no_plot,
                            command="agrinav " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    ref = m["reference"]
    print(f"replayed {bag.name}: {m['bag']['duration_s']:.1f} s in {ref['wall_s']:.2f} s "
          f"({ref['real_time_factor']:.0f}x real time)")
    if ref["offered"] == 0:
        print(f"  yaw mode {m['yaw']['mode']}: no /fix played, so no GPS track to compare the IMU yaw with")
        print("  reference: no /fix played (dead reckoning on IMU + wheel odometry only)")
    else:
        med = m["yaw"]["fused_heading_vs_track"].get("median_deg", math.nan)
        print(f"  yaw mode {m['yaw']['mode']}: IMU yaw offset to the GPS track {m['yaw']['offset_deg']:.1f} deg; "
              "fused heading - track median " + (f"{med:.1f} deg" if math.isfinite(med) else "n/a (too little track)"))
        rms = ref["fix_residual"]["rms_m"]
        print(f"  reference: {ref['accepted']}/{ref['offered']} fixes fused, fix residual RMS "
              + (f"{rms:.2f} m" if math.isfinite(rms) else "n/a (no fix fused)"))
    if "outage" in m:
        o = m["outage"]
        print(f"  /fix masked {o['start_s']:.0f}-{o['end_s']:.0f} s ({o['distance_m']:.0f} m driven): drift "
              f"{o['drift_m']:.2f} m at the end (EKF std {o['ekf_position_std_m']:.2f} m), "
              f"max {o['max_drift_m']:.2f} m; "
              f"re-acquired {o['reacquired_after_s']:.1f} s after")
    print(f"  outputs: {out}/metrics.json" + ("" if args.no_plot else f", {out}/tracks.png"))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="agrinav")
    sub = ap.add_subparsers(dest="command", required=True)
    register(sub)
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except config.ConfigError as e:
        import sys

        print(f"agrinav replay: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    import sys

    sys.exit(main())
