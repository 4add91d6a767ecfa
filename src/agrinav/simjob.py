"""The main job: run a scenario closed loop in simulated time, then measure and report it.

``run_scenario`` wires the simulator node and the navigation nodes on an in-process executor,
records every topic the report needs into 1-D series, computes ``metrics.json`` and, unless told
not to, writes the figures and ``report.html`` under ``out_dir``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agrinav import __version__, config
from agrinav.labels import RICE, WEED
from agrinav.machine import machine_description
from agrinav.msgs import topics, yaw_from_quaternion
from agrinav.nodes.localization import LocalizationNode
from agrinav.nodes.spray import detection_hypotheses, reason_codes
from agrinav.report import metrics as M
from agrinav.runtime.executor import Executor
from agrinav.scenario import Scenario
from agrinav.sim.world import World
from agrinav.spray.discrimination import sort_boxes

log = logging.getLogger("agrinav.sim")

# The spec's reported numbers, shown beside ours in the report (metric key, spec text, target).
SPEC_TABLE = [
    # judged on this one run; the target itself is for the median of 20 seeds (agrinav bench nav)
    ("localization.drift_at_outage_end_m", "2.46 m (20 s outage)",
     "<= 0.20 m in this run (the target: the median of 20 seeds, BENCH_NAVIGATION.md)", 0.20),
    ("rows.confidence_min", "> 0.9 throughout", ">= 0.9", 0.9),
    ("control.cross_track_max_m", "within +-0.3 m", "<= 0.3 m", 0.3),
    ("control.cross_track_rms_m", "not reported", "<= 0.025 m", 0.025),
    ("control.speed_mean_mps", "0.33 m/s nominal", "", None),
    ("gnss.outage_detected_s", "~17 s (outage at 15 s)", "<= 17 s", 17.0),
    ("gnss.reacquired_s", "~35 s", "<= 36 s", 36.0),
    ("timing.real_time_factor", "not reported (ROS Noetic, real time)", ">= 50x", 50.0),
    ("spray.rice_plants_sprayed", "not measured (hardcoded rice veto)", "0", 0.0),
    ("spray.weed_hit_rate", "not measured", "", None),
]


class Recorder:
    """Taps topics on the executor and accumulates the series the metrics and figures use."""

    def __init__(self, ex: Executor, world: World):
        self.world = world
        self.ex = ex
        self.s: dict[str, list] = {}
        self.detections: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []  # (stamp, boxes, labels, weed scores)
        ex.tap(topics.LOCALIZATION_POSE, self.on_pose)
        ex.tap(topics.GNSS_STATUS, self.on_gnss)
        ex.tap(topics.CROP_ROW_STATE, self.on_rows)
        ex.tap(topics.ROW_CENTERLINE, self.on_centerline)
        ex.tap(topics.CMD_VEL, self.on_cmd)
        ex.tap(topics.GROUND_TRUTH, self.on_truth)

    def _add(self, **kv) -> None:
        for k, v in kv.items():
            self.s.setdefault(k, []).append(v)

    def on_truth(self, msg) -> None:
        p = msg.pose.pose
        self._add(**{"gt.t": msg.header.stamp, "gt.x": p.position.x, "gt.y": p.position.y,
                     "gt.yaw": yaw_from_quaternion(p.orientation)})

    def on_pose(self, msg) -> None:
        p = msg.pose.pose
        c = msg.pose.covariance
        self._add(**{"pose.t": msg.header.stamp, "pose.x": p.position.x, "pose.y": p.position.y,
                     "pose.yaw": yaw_from_quaternion(p.orientation), "pose.var_x": c[0], "pose.var_y": c[7],
                     "pose.cov_xy": c[1], "pose.var_yaw": c[35]})

    def on_gnss(self, msg) -> None:
        self._add(**{"gnss.t": msg.header.stamp, "gnss.status": msg.status,
                     "gnss.time_since_fix": min(msg.time_since_last_fix, 1e6), "gnss.q_inflation": msg.q_inflation})

    def on_rows(self, msg) -> None:
        self._add(**M.row_state_sample(msg))

    def on_centerline(self, msg) -> None:
        self._add(**{"cl.t": msg.header.stamp, "cl.lateral_offset": msg.lateral_offset,
                     "cl.heading_error": msg.heading_error, "cl.row_width": msg.row_width,
                     "cl.valid": int(msg.valid)})

    def tap_spray(self) -> None:
        self.ex.tap(topics.SPRAY_COMMAND, self.on_spray)
        self.ex.tap(topics.DETECTIONS, self.on_detections)

    def on_detections(self, msg) -> None:
        """Each frame's boxes as the boom reads them (rice-first), for the veto-cause analysis."""
        boxes, hyps = detection_hypotheses(msg)
        fb = sort_boxes(boxes, hyps, 1 << 30, 1 << 30)  # the detector clips to the image; no size check here
        if fb.problem is None:  # a malformed frame adds no weeds on the boom either
            self.detections.append((msg.header.stamp, fb.boxes, np.where(fb.rice, RICE, WEED), fb.weed_score))

    def on_spray(self, msg) -> None:
        self._add(**{"spray.t": msg.header.stamp, "spray.open": [float(o) for o in msg.nozzle_open],
                     "spray.reason": reason_codes(msg)})

    def on_cmd(self, msg) -> None:
        self._add(**{"cmd.t": self.ex.now(), "cmd.v": msg.linear.x, "cmd.w": msg.angular.z})

    def series(self, loc_node: LocalizationNode) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v, dtype=float) for k, v in self.s.items()}
        # ground truth (published at the simulator's truth rate) interpolated at the pose and
        # centerline stamps; yaw is unwrapped first
        gt_t, gt_yaw = out.pop("gt.t"), np.unwrap(out.pop("gt.yaw"))
        gt_x, gt_y = out.pop("gt.x"), out.pop("gt.y")
        t = out["pose.t"]
        out["truth.x"], out["truth.y"] = np.interp(t, gt_t, gt_x), np.interp(t, gt_t, gt_y)
        out["truth.yaw"] = np.angle(np.exp(1j * np.interp(t, gt_t, gt_yaw)))
        out["truth.distance"] = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(out["truth.x"]),
                                                                          np.diff(out["truth.y"])))])
        tc = out["cl.t"]
        cx, cy = np.interp(tc, gt_t, gt_x), np.interp(tc, gt_t, gt_y)
        off, heading = self.world.field.corridor_offset(cx, cy)
        yaw_c = np.interp(tc, gt_t, gt_yaw)
        out["cl.true_cross_track"] = np.asarray(off, float)
        out["cl.true_heading_error"] = np.angle(np.exp(1j * (yaw_c - np.asarray(heading, float))))
        fixes = loc_node.fix_log
        out["fix.t"] = np.array([f[0] for f in fixes], float)
        out["fix.x"] = np.array([f[1] for f in fixes], float)
        out["fix.y"] = np.array([f[2] for f in fixes], float)
        out["fix.accepted"] = np.array([f[3] for f in fixes], float)
        fld = self.world.field
        out["field.x"] = np.asarray(fld.plants_x, float)
        out["field.y"] = np.asarray(fld.plants_y, float)
        out["field.kind"] = np.asarray(fld.kind, float)
        out["field.height"] = np.asarray(fld.height, float)
        return out


@dataclass
class RunResult:
    metrics: dict
    series: dict
    out_dir: Path | None


def run_scenario(sc: Scenario, out_dir: str | Path | None = None, progress: bool = False,
                 report: bool = True, command: str = "", record_bag: bool = False) -> RunResult:
    """Run ``sc`` closed loop; write metrics.json (+ series.npz, figures, report.html) to ``out_dir``.

    ``record_bag``: also write every topic of the run as a ROS 2 bag (MCAP) to ``out_dir/bag``.
    """
    from agrinav.stack import build_nodes

    world = World(sc.world_params(), seed=sc.seed)
    ex = Executor()
    # the spraying path (simulated camera -> detector -> boom, rice veto last) when detection.enabled
    nodes = build_nodes(sc, ["sim", "stack"], world=world)
    rec = Recorder(ex, world)
    for n in nodes.values():
        ex.add_node(n)
    loc, rows = nodes["localization"], nodes["row_detection"]
    cam_node, det_node, spray_node = (nodes.get(k) for k in ("camera", "weed_detection", "spray"))
    if spray_node is not None:
        rec.tap_spray()
    recorder = None
    if record_bag:
        if out_dir is None:
            raise ValueError("record_bag needs an out_dir")
        from agrinav.runtime.bag import BagRecorder

        bag_path = Path(out_dir) / "bag"
        if bag_path.exists():
            import shutil

            log.warning("--record: replacing the existing bag %s", bag_path)
            shutil.rmtree(bag_path)
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        recorder = BagRecorder(ex, bag_path, [t for t in topics.TOPICS if not t.startswith(("/camera", "/weeddet",
                                                                                              "/spray"))])

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=round(sc.duration_s, 1), unit="sim s", desc=f"sim {sc.name}", leave=False,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} sim s [{elapsed}<{remaining}]")
    last = [0.0]

    def on_event(t: float) -> None:
        if t - last[0] >= 0.5:
            bar.update(round(t - last[0], 1))
            last[0] = round(t, 1)

    wall0 = time.perf_counter()
    ex.run_until(sc.duration_s, on_event if bar is not None else None)
    wall = time.perf_counter() - wall0
    if recorder is not None:
        recorder.close()
    if bar is not None:
        bar.update(max(0.0, round(sc.duration_s - last[0], 1)))
        bar.close()

    series = rec.series(loc)
    scd = config.to_dict(sc)
    metrics = {
        "scenario": {"name": sc.name, "seed": sc.seed, "duration_s": sc.duration_s},
        "localization": M.localization_metrics(series, scd),
        "rows": M.row_metrics(series),
        "control": M.control_metrics(series),
        "gnss": M.gnss_metrics(series, scd),
        "timing": {
            "wall_s": wall,
            "real_time_factor": sc.duration_s / wall if wall > 0 else math.inf,
            "row_detect_ms_median": float(np.median(rows.detect_ms)) if rows.detect_ms else math.nan,
            "row_detect_ms_p95": float(np.percentile(rows.detect_ms, 95)) if rows.detect_ms else math.nan,
            "machine": machine_description(),
        },
        "safety": {"stop_reasons": dict(nodes["centerline"].stop_reasons),
                   "status_changes": [{"t_s": t, "state": s, "reason": r} for t, s, r in nodes["centerline"].status_log]},
        "spray": _spray_metrics(sc, series, cam_node, det_node, spray_node, rec.detections),
        "messages": dict(ex.message_counts),
        "agrinav_version": __version__,
    }
    result = RunResult(metrics, series, Path(out_dir) if out_dir else None)
    if out_dir is not None:
        write_outputs(result, sc, report=report, command=command)
    return result


def _evidence_by_truth(log, field, series: dict, scan_height_m: float, radius_m: float = 0.08) -> dict:
    """The LiDAR term's verdicts against the truth: {verdict: {what the box was on: count}}.

    Each judged weed box's footprint centre (base_link at its frame's stamp) is placed with the TRUE pose
    and matched to the nearest plant base within ``radius_m``: a weed taller or shorter than the scan
    plane, a rice hill, or nothing (a false box)."""
    from agrinav.fusion.lidar_evidence import CONTRADICTED, SUPPORTED
    from agrinav.sim.field import KIND_CROP

    out: dict[str, dict[str, int]] = {}
    if not log:
        return out
    t, cx, cy, ev = (np.asarray(v, float) for v in zip(*log))
    yaw = np.interp(t, series["pose.t"], np.unwrap(series["truth.yaw"]))
    x = np.interp(t, series["pose.t"], series["truth.x"]) + cx * np.cos(yaw) - cy * np.sin(yaw)
    y = np.interp(t, series["pose.t"], series["truth.y"]) + cx * np.sin(yaw) + cy * np.cos(yaw)
    px, py = np.asarray(field.plants_x), np.asarray(field.plants_y)
    for xi, yi, vi in zip(x, y, ev):
        d = np.hypot(px - xi, py - yi)
        k = int(np.argmin(d)) if d.size else -1
        if k < 0 or not d[k] <= radius_m:  # (a non-finite centre matches nothing)
            what = "no plant"
        elif field.kind[k] == KIND_CROP:
            what = "rice"
        else:
            what = "weed above the scan plane" if field.height[k] > scan_height_m else "weed below the scan plane"
        verdict = "supported" if vi == SUPPORTED else ("contradicted" if vi == CONTRADICTED else "neutral")
        out.setdefault(verdict, {}).setdefault(what, 0)
        out[verdict][what] += 1
    return out


def _veto_causes_by_weed(sc: Scenario, series: dict, truth: list, detections: list) -> dict:
    """``report.spray.veto_cause_flags`` per frame, joined per weed over the run: a flag holds when it held
    in at least one frame that showed the weed (``found`` in one frame, a twin in another: the veto reads
    every remembered frame), counted over the weeds under the boom that were found. ``frames_unmatched``:
    detection frames with no camera frame of the same stamp (left out; 0 when the join is sound)."""
    from agrinav.fusion.camera import GroundCamera
    from agrinav.report.spray import VETO_FLAGS, boom_passes, veto_cause_counts, veto_cause_flags

    cam = GroundCamera(sc.camera)
    by_stamp = {round(float(t), 6): (b, lab, ids) for t, b, lab, ids in truth}
    seen: dict[int, dict[str, bool]] = {}
    unmatched = 0
    for t, boxes, labels, weed_score in detections:
        gt = by_stamp.get(round(float(t), 6))
        if gt is None:
            unmatched += 1
            continue
        if len(gt[2]) == 0:
            continue
        gt_boxes, gt_labels, ids = np.asarray(gt[0], float), np.asarray(gt[1]), np.asarray(gt[2])
        weeds, flags = veto_cause_flags(boxes, labels, weed_score, cam.box_footprints(boxes), gt_boxes, gt_labels,
                                        cam.box_footprints(gt_boxes), sc.spray.discrimination.rice_margin_m,
                                        sc.spray.discrimination.weed_gate)
        for j, g in enumerate(weeds):
            f = seen.setdefault(int(ids[g]), dict.fromkeys(VETO_FLAGS, False))
            for k in VETO_FLAGS:
                f[k] |= bool(flags[k][j])
    pid = np.asarray(series["plant.id"], np.int64)
    under, _ = boom_passes(series, series["plant.quad"], sc.spray.boom)
    under_ids = set(pid[under & (series["plant.label"] == WEED)].tolist())
    rows = [f for i, f in seen.items() if i in under_ids]
    out = veto_cause_counts({k: np.array([f[k] for f in rows], bool) for k in VETO_FLAGS})
    out["frames_unmatched"] = unmatched
    if unmatched:
        log.warning("veto causes: %d detection frames had no camera frame of the same stamp (left out)", unmatched)
    return out


def _spray_metrics(sc: Scenario, series: dict, cam_node, det_node, spray_node, detections: list = ()) -> dict:
    """The spraying path's metrics (report.spray), or {"enabled": False} when it did not run."""
    if cam_node is None:
        return {"enabled": False}
    from agrinav.report.spray import plant_footprints, spray_metrics

    fps = plant_footprints(cam_node.truth, sc.camera, series["pose.t"], series["truth.x"], series["truth.y"],
                           series["truth.yaw"])
    series["plant.id"] = np.array(sorted(fps), float)
    series["plant.label"] = np.array([fps[i][0] for i in sorted(fps)], float)
    series["plant.quad"] = np.array([fps[i][1] for i in sorted(fps)], float).reshape(-1, 4, 2)
    m = spray_metrics(series, fps, sc.spray.boom)
    total = max(1, sum(spray_node.reason_counts.values()))
    lat = det_node.latency_ms
    m.update({"enabled": True, "model": sc.detection.model, "frames": cam_node.frame,
              "frames_used": spray_node.frames_used, "frames_dropped": dict(spray_node.frames_dropped),
              "images_rejected": dict(det_node.rejected), "map_clears": spray_node.map_clears,
              "lidar_evidence": dict(spray_node.evidence_counts),
              "lidar_scans_dropped": dict(spray_node.scans_dropped),
              "roi": {"enabled": sc.spray.roi.enabled, **spray_node.roi_counts},
              "lidar_evidence_by_truth": _evidence_by_truth(spray_node.evidence_log, cam_node.sensor.field, series,
                                                            sc.lidar.mount_height_m),
              "reasons": {k: v / total for k, v in sorted(spray_node.reason_counts.items())},
              "veto_causes": _veto_causes_by_weed(sc, series, cam_node.truth, detections),
              "detector_ms_median": float(np.median(lat)) if lat else math.nan,
              "detector_ms_p95": float(np.percentile(lat, 95)) if lat else math.nan,
              "camera_render_ms_median": float(np.median(cam_node.render_ms)) if cam_node.render_ms else math.nan})
    return m


def spec_rows(metrics: dict) -> list[dict]:
    rows = []
    spraying = bool(metrics.get("spray", {}).get("enabled"))
    for key, spec, target, bound in SPEC_TABLE:
        if key == "timing.real_time_factor" and spraying:
            # rendering camera frames and running the CNN on the CPU dominates a run with the spraying path;
            # the navigation stack's own >= 50x is benchmarked without it (agrinav bench nav)
            target, bound = ">= 1x with camera + CNN in the loop (navigation alone >= 50x: bench nav)", 1.0
        group, name = key.split(".", 1)
        v = metrics.get(group, {}).get(name, math.nan)
        ok = None
        if bound is not None and isinstance(v, (int, float)) and math.isfinite(v):
            ok = v >= bound if key in ("rows.confidence_min", "timing.real_time_factor") else v <= bound
        rows.append({"metric": key, "spec": spec, "measured": _fmt(v), "target": target, "pass": ok})
    return rows


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _json_safe(o):
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, (np.floating, np.integer)):
        return _json_safe(o.item())
    return o


def write_outputs(result: RunResult, sc: Scenario, report: bool = True, command: str = "") -> None:
    out = result.out_dir
    assert out is not None
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(_json_safe(result.metrics), indent=2, sort_keys=True) + "\n")
    scd = config.to_dict(sc)
    import yaml

    (out / "scenario.yaml").write_text(yaml.safe_dump(scd, sort_keys=False))
    np.savez_compressed(out / "series.npz", **result.series)
    if result.metrics.get("spray", {}).get("enabled"):  # the GPS-logged spray map, as a tractor logs it
        from agrinav.report.spray import spray_log_geojson

        log_map = spray_log_geojson(result.series, sc.spray.boom, sc.gnss.local_frame())
        (out / "spray_log.geojson").write_text(json.dumps(log_map) + "\n")
    if report:
        from agrinav.report.figures import make_figures
        from agrinav.report.html import write_report

        scd["_command"] = command
        figs = make_figures(result.series, scd, out)
        write_report(out, result.metrics, figs, scd, spec_rows(result.metrics))
