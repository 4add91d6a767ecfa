"""``agrinav bench spray``: what the detector + discrimination + rice veto would spray, frame by frame.

On synthetic paddy images, whose camera (height, pitch, field of view) is known, every ground cell
the camera sees (``cell_m`` x ``cell_m``, one nozzle swath by one spray patch, within ``max_range_m``
of the camera) is decided by :func:`~agrinav.spray.discrimination.spray_command` from the detector's
boxes projected onto the ground. The ground truth's boxes, projected the same way, score it:

- ``rice_plants_sprayed``: rice plants whose footprint touches an opened cell (the safety number; the
  spec asks for "the acceptable false-spray-on-rice rate" and never states one),
- ``weeds_hit``: weeds whose footprint touches an opened cell,
- ``sprayed_fraction``: opened cells / seen cells (herbicide relative to broadcast spraying),
- the same for the *oracle* (the ground-truth boxes as detections): the most the veto geometry allows,
  also by nozzle pitch (``ORACLE_PITCHES``: the cells as 0.1, 0.05 and 0.025 m squares, at the
  default 0.05 m margin): what a finer boom would free with a perfect detector.

Swept: the detector's rice threshold (what the veto gets to see: 0.25 is the spec's deployment
threshold), the weed gate (0.5 spec) and the veto margin.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np

from agrinav.labels import RICE, WEED
from agrinav.report.spray import veto_causes

RICE_THRESHOLDS = (0.25, 0.1, 0.05)
VETO_MARGIN_M, VETO_GATE = 0.05, 0.5  # the default boom's margin and weed gate, for the veto-cause analysis
WEED_GATES = (0.15, 0.3, 0.5)
MARGINS = (0.0, 0.05)
#: nozzle pitches (m; each nozzle's swath and patch length) of the oracle-by-pitch table, at the default margin
ORACLE_PITCHES = (0.1, 0.05, 0.025)


def frame_camera(meta: dict, width: int, height: int):
    """The GroundCamera of a synthetic image (camera at base_link's origin, ``meta`` from the generator)."""
    from agrinav.fusion.camera import CameraParams, GroundCamera

    return GroundCamera(CameraParams(width=width, height=height, hfov_deg=float(meta["camera_hfov_deg"]), x_m=0.0,
                                     z_m=float(meta["camera_height_m"]), pitch_deg=float(meta["camera_angle_deg"])))


def ground_cells(view: np.ndarray, cell_m: float, max_range_m: float) -> np.ndarray:
    """(N, 4, 2) square cells of a grid (origin at 0, 0) that lie wholly inside ``view`` within range."""
    from agrinav.spray import geometry

    x0, x1 = max(0.0, view[:, 0].min()), min(max_range_m, view[:, 0].max())
    y0, y1 = view[:, 1].min(), view[:, 1].max()
    xs = np.arange(math.floor(x0 / cell_m), math.ceil(x1 / cell_m)) * cell_m
    ys = np.arange(math.floor(y0 / cell_m), math.ceil(y1 / cell_m)) * cell_m
    if len(xs) == 0 or len(ys) == 0:
        return np.zeros((0, 4, 2))
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cells = geometry.rectangles(gx.ravel(), gx.ravel() + cell_m, gy.ravel(), gy.ravel() + cell_m)
    return cells[geometry.contains(view[None], cells)[0]]


def _score(cells, opened, gt_fp, gt_labels) -> dict:
    from agrinav.spray import geometry

    hit = geometry.overlaps(gt_fp, cells[opened]).any(axis=1) if opened.any() and len(gt_fp) else \
        np.zeros(len(gt_fp), bool)
    return {"rice": int((gt_labels == RICE).sum()), "rice_sprayed": int((hit & (gt_labels == RICE)).sum()),
            "weeds": int((gt_labels == WEED).sum()), "weeds_hit": int((hit & (gt_labels == WEED)).sum()),
            "cells": int(len(cells)), "cells_sprayed": int(opened.sum()),
            "frames_rice_sprayed": int((hit & (gt_labels == RICE)).any())}


def _add(acc: dict, d: dict) -> None:
    for k, v in d.items():
        acc[k] = acc.get(k, 0) + v


def _rates(acc: dict, frames: int) -> dict:
    return {"rice_plants": acc["rice"], "rice_plants_sprayed": acc["rice_sprayed"],
            "rice_sprayed_rate": acc["rice_sprayed"] / max(1, acc["rice"]),
            "weeds": acc["weeds"], "weeds_hit": acc["weeds_hit"], "weed_hit_rate": acc["weeds_hit"] / max(1, acc["weeds"]),
            "sprayed_fraction": acc["cells_sprayed"] / max(1, acc["cells"]),
            "frames": frames, "frames_with_rice_sprayed": acc["frames_rice_sprayed"]}


def bench_spray(model: str = "bundled", dataset: str = "synthetic:999:200", cell_m: float = 0.10,
                max_range_m: float = 3.0, progress: bool = True) -> dict:
    from tqdm import tqdm

    from agrinav.nodes.weed_detection import WeedDetectionParams
    from agrinav.perception.thresholds import detection_problem
    from agrinav.perception.detect import load_detector
    from agrinav.perception.evaluate import box_iou
    from agrinav.perception.train import open_checked
    from agrinav.machine import machine_description
    from agrinav.spray.discrimination import DiscriminationParams, GroundDetections, spray_command

    ds, _ = open_checked(dataset, False, preflight=False, role="eval", keep_empty=True)  # bare frames too
    det = load_detector(model)
    node = WeedDetectionParams()
    configs = list(itertools.product(RICE_THRESHOLDS, WEED_GATES, MARGINS))
    accs = {c: {} for c in configs}
    oracle = {m: {} for m in MARGINS}
    by_pitch = {c: {} for c in ORACLE_PITCHES}  # the oracle at the default margin, by nozzle pitch
    resolved = {}  # analysis only: rice boxes beaten by a weed box on the same plant ignored (not in the node)
    frames = 0
    twins = {"weed_detections_above_0.5": 0, "with_rice_box_iou_0.5": 0}  # class confusion on the same plant
    twin_scores = []  # the best twin rice score of each such weed detection
    causes = {}  # rice boxes near the weeds the detector found (veto_causes, summed over frames)
    for i in tqdm(range(len(ds.samples)), desc="spray bench", disable=not progress, leave=False):
        s = ds.samples[i]
        img = ds.load_image(i)
        cam = frame_camera(s.meta, s.width, s.height)
        view = cam.image_footprint()
        if not np.isfinite(view).all():
            continue
        cells = ground_cells(view, cell_m, max_range_m)
        if len(cells) == 0:
            continue
        frames += 1
        gt_fp = cam.box_footprints(np.asarray(s.boxes, np.float64))
        gt_labels = np.asarray(s.labels, np.int64)
        # as the weed_detection node runs it: up to its candidate limit through NMS, and no frame past its limits
        pred = det.predict(img, score_threshold={RICE: min(RICE_THRESHOLDS), WEED: min(WEED_GATES)},
                           max_detections=node.max_detections, candidate_limit=node.max_candidates)
        why = detection_problem(pred, node.max_detections, node.max_candidates)
        if why is not None:
            raise RuntimeError(f"frame {i}: {why}; the weed_detection node would refuse it")
        p_fp = cam.box_footprints(pred["boxes"])
        rmask = pred["labels"] == RICE  # every rice box the veto sees (>= the lowest rice threshold)
        wmask = pred["labels"] == WEED
        iou = box_iou(pred["boxes"][rmask], pred["boxes"][wmask]) >= 0.5  # (rice, weed): the same plant
        confident = pred["scores"][wmask] > 0.5
        twins["weed_detections_above_0.5"] += int(confident.sum())
        twins["with_rice_box_iou_0.5"] += int((iou.any(axis=0) & confident).sum())
        twin_best = np.where(iou, pred["scores"][rmask][:, None], 0.0).max(axis=0, initial=0.0)  # per weed box
        twin_scores.extend(twin_best[confident & iou.any(axis=0)].tolist())
        _add(causes, veto_causes(pred["boxes"], pred["labels"], pred["scores"], p_fp, np.asarray(s.boxes, np.float64),
                                 gt_labels, gt_fp, margin_m=VETO_MARGIN_M, gate=VETO_GATE))
        truth = GroundDetections(gt_fp, gt_labels, np.ones(len(gt_labels)))
        for m in MARGINS:
            opened, _ = spray_command(cells, view[None], truth, DiscriminationParams(weed_gate=0.5, rice_margin_m=m))
            _add(oracle[m], _score(cells, opened, gt_fp, gt_labels))
        for c in ORACLE_PITCHES:
            fine = ground_cells(view, c, max_range_m)
            opened, _ = spray_command(fine, view[None], truth, DiscriminationParams(weed_gate=0.5,
                                                                                    rice_margin_m=VETO_MARGIN_M))
            _add(by_pitch[c], _score(fine, opened, gt_fp, gt_labels))
        # analysis: what per-plant resolution (a rice box with IoU >= 0.5 to a higher-scoring weed box is that
        # plant's losing hypothesis) would do to the default setting; the node does NOT do this
        keep_r = rmask.copy()
        beaten = (iou & (pred["scores"][wmask][None, :] > pred["scores"][rmask][:, None])).any(axis=1)
        keep_r[np.flatnonzero(rmask)[beaten]] = False
        keep = keep_r | wmask
        g = GroundDetections(p_fp[keep], pred["labels"][keep], pred["scores"][keep])
        opened, _ = spray_command(cells, view[None], g, DiscriminationParams(weed_gate=0.5, rice_margin_m=0.05))
        _add(resolved, _score(cells, opened, gt_fp, gt_labels))
        for rice_thr, gate, m in configs:
            keep = ((pred["labels"] == RICE) & (pred["scores"] >= rice_thr)) | (pred["labels"] == WEED)
            g = GroundDetections(p_fp[keep], pred["labels"][keep], pred["scores"][keep])
            opened, _ = spray_command(cells, view[None], g, DiscriminationParams(weed_gate=gate, rice_margin_m=m))
            _add(accs[(rice_thr, gate, m)], _score(cells, opened, gt_fp, gt_labels))
    twins.update(_twin_score_summary(twin_scores))
    rows = [{"rice_threshold": r, "weed_gate": g, "rice_margin_m": m, **_rates(accs[(r, g, m)], frames)}
            for r, g, m in configs]
    return {"machine": machine_description(), "model": model, "dataset": dataset, "cell_m": cell_m,
            "max_range_m": max_range_m, "frames": frames, "rows": rows, "rice_twins": twins, "veto_causes": causes,
            "per_plant_resolution": _rates(resolved, frames) if resolved else None,
            "oracle": [{"rice_margin_m": m, **_rates(oracle[m], frames)} for m in MARGINS],
            "oracle_by_pitch": [{"pitch_m": c, "rice_margin_m": VETO_MARGIN_M, **_rates(by_pitch[c], frames)}
                                for c in ORACLE_PITCHES]}


def _twin_score_summary(scores: list) -> dict:
    """Median of the twins' rice scores and how many reach the detector's rice thresholds."""
    a = np.asarray(scores, np.float64)
    out = {"twin_rice_score_median": float(np.median(a)) if a.size else None}
    for t in sorted(RICE_THRESHOLDS):
        out[f"twin_rice_score_at_least_{t}"] = int((a >= t).sum())
    return out


def spray_markdown(r: dict) -> str:
    def pct(v):
        return f"{100 * v:.1f} %"

    lines = ["# Spraying benchmark: detector + discrimination + rice veto", "",
             f"Produced by `agrinav bench spray` on: {r['machine']}. Model `{r['model']}`, dataset "
             f"`{r['dataset']}` ({r['frames']} frames), ground cells {r['cell_m']} m, range {r['max_range_m']} m. "
             "Columns: see SPRAYING.md.", "",
             "| detector rice threshold | weed gate | veto margin m | rice plants sprayed | weeds hit | area sprayed |"
             " frames with rice sprayed |",
             "|---|---|---|---|---|---|---|"]
    for row in r["rows"]:
        lines.append(f"| {row['rice_threshold']} | {row['weed_gate']} | {row['rice_margin_m']} | "
                     f"{row['rice_plants_sprayed']} / {row['rice_plants']} ({pct(row['rice_sprayed_rate'])}) | "
                     f"{row['weeds_hit']} / {row['weeds']} ({pct(row['weed_hit_rate'])}) | "
                     f"{pct(row['sprayed_fraction'])} | {row['frames_with_rice_sprayed']} / {row['frames']} |")
    tw = r.get("rice_twins")
    if tw:
        lines += ["", f"Weed detections above 0.5 that also have a rice box (score >= {min(RICE_THRESHOLDS)}) with IoU >= "
                      f"0.5 on them: {tw['with_rice_box_iou_0.5']} of {tw['weed_detections_above_0.5']} - the rice-first "
                      "reading vetoes those."]
        if tw.get("twin_rice_score_median") is not None:
            at = ", ".join(f"{tw[f'twin_rice_score_at_least_{t}']} at >= {t}" for t in sorted(RICE_THRESHOLDS))
            lines[-1] += (f" Their best twin's rice score: median {tw['twin_rice_score_median']:.3f}; {at}.")
    vc = r.get("veto_causes")
    if vc and vc.get("found"):
        lines += ["", f"Rice boxes near the weeds the detector found (`veto_causes`, an analysis: per frame, a weed box "
                      f"above {VETO_GATE} with IoU >= 0.5 on a true weed; every rice box returned (>= {min(RICE_THRESHOLDS)}) "
                      f"whose footprint comes within {VETO_MARGIN_M} m of the weed's true footprint; an upper bound of what "
                      f"can veto it, since the boom measures from the nozzle patch): {vc['found']} found, {vc['near']} with "
                      f"a rice box near - a twin on the weed itself for {vc['twin']}, a box on a real rice plant (IoU >= 0.5) "
                      f"for {vc['real_rice']}, a loose box on one (IoU 0.1-0.5) for {vc['loose_rice']}, another box for "
                      f"{vc['other']}. A true rice footprint lies within the margin of {vc['true_rice_near']}; "
                      f"{vc['cnn_only']} have rice boxes near them but no true rice (what a detector without those boxes "
                      "could free)."]
    pr = r.get("per_plant_resolution")
    if pr:
        lines += ["", "Analysis, not what the boom does: if a rice box with IoU >= 0.5 to a higher-scoring weed box were "
                      f"ignored (per-plant argmax; rice >= {min(RICE_THRESHOLDS)}, gate 0.5, margin 0.05 m): rice plants sprayed "
                      f"{pr['rice_plants_sprayed']} / {pr['rice_plants']} in {pr['frames_with_rice_sprayed']} frames, weeds hit "
                      f"{pr['weeds_hit']} / {pr['weeds']} ({pct(pr['weed_hit_rate'])}), area sprayed {pct(pr['sprayed_fraction'])}."]
    lines += ["", "Oracle (ground-truth boxes as detections, gate 0.5):", "",
              "| veto margin m | rice plants sprayed | weeds hit | area sprayed |", "|---|---|---|---|"]
    for row in r["oracle"]:
        lines.append(f"| {row['rice_margin_m']} | {row['rice_plants_sprayed']} / {row['rice_plants']} | "
                     f"{row['weeds_hit']} / {row['weeds']} ({pct(row['weed_hit_rate'])}) | "
                     f"{pct(row['sprayed_fraction'])} |")
    if r.get("oracle_by_pitch"):
        lines += ["", f"Oracle by nozzle pitch (each nozzle's swath and patch as a square of that side; veto margin "
                      f"{VETO_MARGIN_M} m): what a finer boom would free with a perfect detector.", "",
                  "| nozzle pitch m | rice plants sprayed | weeds hit | area sprayed |", "|---|---|---|---|"]
        for row in r["oracle_by_pitch"]:
            lines.append(f"| {row['pitch_m']} | {row['rice_plants_sprayed']} / {row['rice_plants']} | "
                         f"{row['weeds_hit']} / {row['weeds']} ({pct(row['weed_hit_rate'])}) | "
                         f"{pct(row['sprayed_fraction'])} |")
    return "\n".join(lines) + "\n"


def write(r: dict, out_dir: Path) -> None:
    from agrinav.simjob import _json_safe

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_spray.json").write_text(json.dumps(_json_safe(r), indent=1, default=str) + "\n")
    (out_dir / "BENCH_SPRAY.md").write_text(spray_markdown(r))
