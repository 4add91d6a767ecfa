"""Detection metrics: COCO AP (pycocotools), VOC AP50, and the relaxed IoU 0.25 figures of the spec.

Everything is computed from two lists with one entry per image (prediction entries that share an
``image_id`` are joined, :func:`per_image`; ground-truth ones may not)::

    ground truth   {"image_id", "width", "height", "boxes" (K,4) xyxy px, "labels" (K,) in {1, 2},
                    optionally "difficult" (K,) bool}
    predictions    {"image_id", "boxes" (D,4) xyxy px, "scores" (D,), "labels" (D,)}

Difficult boxes (Pascal VOC's flag; COCO's ``iscrowd``) follow both protocols: they are not counted as
ground truth and a detection on one is neither a true nor a false positive (given to COCOeval as crowd
regions: a detection is ignored when its intersection with one covers >= the IoU threshold of its own
area; in the VOC AP when it matches no ordinary box and its IoU with a difficult one is >= 0.5). ``per_class.<name>.num_difficult`` counts them.
The relaxed figures count them as ordinary ground truth.

Metrics (all in [0, 1]; ``None`` where a class has no ground truth):

- ``AP``   COCO AP averaged over IoU 0.50:0.05:0.95 and over classes (pycocotools ``COCOeval``,
  101-point interpolated precision, ``maxDets`` = ``max_detections``, area range "all").
- ``AP50`` / ``AP75`` / ``AP25``: the same at a single IoU threshold (0.5, 0.75, and the relaxed 0.25).
- ``per_class.<name>.{AP, AP50, AP75, AP25, AP50_voc, num_gt, num_pred}``; ``AP50_voc`` is the
  PASCAL VOC 2010+ all-point AP: precision made monotone, ``AP = sum_i (r_i - r_{i-1}) p_interp(r_i)``,
  detections greedily matched by descending score to the unmatched GT of the same class with the highest
  IoU >= 0.5.
- ``mAP50_voc``: mean of the per-class ``AP50_voc``.
- ``per_class.<name>.operating_points``: thresholds read off the same VOC PR curve at IoU 0.5
  (:func:`operating_points`): precision and recall at the deployment threshold, the F1-best threshold,
  the lowest threshold with precision >= 0.9 and the highest with recall >= 0.95.
- ``by_size.<small|medium|large>.{AP, AP50, num_gt}`` and ``per_class.<name>.by_size.<size>.{AP50,
  num_gt}``: COCOeval's area ranges (ground-truth box area in original image pixels: small < 32^2,
  medium 32^2 to 96^2, large > 96^2; a detection outside the range that matches nothing is ignored,
  as in COCO); ``num_gt`` counts the ordinary (not difficult) boxes in the range.
- ``relaxed``: the spec's cross-dataset diagnosis ("at a relaxed IoU threshold of 0.25, 5.6 percent of
  predictions overlap with ground-truth boxes"; "precision at IoU 0.5 was 0.4 percent"), over predictions
  at or above the deployment thresholds (rice 0.25, weed 0.15):
  ``fraction_pred_iou25`` = share whose best IoU with a same-class GT is >= 0.25,
  ``fraction_pred_iou25_any_class`` = the same with GT of any class, ``precision50`` = share matched
  one-to-one at IoU 0.5 (greedy, by score), ``recall50`` = share of GT so matched, ``num_pred``;
  ``tp_confidence.<label>.{num, min, p05, median, p95, max}``: the scores of those matched detections
  (the spread of confidence on plants actually found: the spec quotes a rice range of 0.32 to 0.95).

- ``ranking_bound`` (only with ``with_ranking_bound=True``; ``agrinav eval`` computes it): how far
  re-scoring the same boxes could go. Each image's detections of a class are first cut to their
  ``max_detections`` best, as COCOeval's plain AP sees them. ``recall_ceiling.<name>`` = share of a class's ordinary boxes that some
  detection of that class overlaps at IoU >= 0.5 (``recall_ceiling_any_class.<name>``: a detection of
  either class): no re-scoring of these detections finds more, so it caps their AP50 too.
  ``AP50`` / ``per_class.<name>.AP50`` = COCO AP50 of one reachable re-ranking, an oracle: the
  detections that take a box under COCO's matching (by score, each takes the free ordinary same-class
  box it overlaps most at IoU >= 0.5) move above all others, keeping their order, and the duplicates
  stay below. It separates the boxes a detector never drew from the ones it drew but ranked badly: a
  second stage, a recalibration or a better score could reach it. It is close to the best re-ranking,
  not proven the best. Re-scoring before NMS, or beyond the cut, could keep boxes these detections do not
  hold.

- ``errors.<name>`` (and ``errors["difficult (any class)"]``) = :func:`error_shares` at IoU 0.5 of the
  detections a deployment call returns (:func:`path_outcomes`; ``agrinav eval --outcomes spec|spray``), not
  of the evaluation's: the shares of each class's boxes found with the right class, only as the other
  class (rice only as weed is what a sprayer's rice veto would miss), only loosely, or missed.
- ``detections.<name>`` = :func:`detection_shares` of the same detections: the shares of each class's
  detections that are true, duplicates, on a difficult box, on a plant of the other class, loose, loose
  on the other class, or on background (the precision side of ``errors``).
- ``labelling_rank`` = :func:`labelling_rank` of :func:`per_image_rows`: how well the uncertainty that
  ``agrinav detect --rank`` ranks unlabelled frames by finds the frames with errors (Spearman, share of
  the errors in the 10 % most uncertain frames, the best share any order reaches, and the same for a
  ranking by detection count).

``AP25`` is what a relaxed evaluation looks like as a ranking metric; ``fraction_pred_iou25`` is the
spec's number. They answer different questions: the first penalises duplicates and misses, the second
only asks whether a prediction lands on some plant.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agrinav.labels import CLASS_NAMES, RICE, WEED
from agrinav.perception.thresholds import (NMS_IOU, SCORE_THRESHOLDS, SPRAY_MAX_CANDIDATES, SPRAY_MAX_DETECTIONS,
                                           SPRAY_SCORE_THRESHOLDS, detection_problem)
from agrinav.perception.uncertainty import frame_entropy

log = logging.getLogger("agrinav.perception.evaluate")

SIZES = ("small", "medium", "large")  # COCOeval's area ranges 1-3 (0 is "all")
SIZE_AREAS = {"small": (0.0, 32.0 ** 2), "medium": (32.0 ** 2, 96.0 ** 2), "large": (96.0 ** 2, 1e10)}
# The deployment calls whose detections ``errors`` / ``detections`` describe (``agrinav eval --outcomes``):
# score floor per label, cap after NMS, candidate limit before it (None: the model's pre_nms_top_k).
# "spec": the spec's thresholds, as ``agrinav detect`` calls the model; "spray": the detection node's call.
DETECTION_PATHS: dict[str, tuple[dict[int, float], int, int | None]] = {
    "spec": (SCORE_THRESHOLDS, 100, None),
    "spray": (SPRAY_SCORE_THRESHOLDS, SPRAY_MAX_DETECTIONS, SPRAY_MAX_CANDIDATES)}
IOU_THRESHOLDS = np.round(np.concatenate([[0.25], np.linspace(0.5, 0.95, 10)]), 2)


# ------------------------------------------------------------------------------------------ pure metrics


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes, (N,4) x (M,4) -> (N,M); |A n B| / |A u B| (continuous coordinates)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def difficult_flags(g: dict) -> np.ndarray:
    """A ground-truth entry's difficult flags (all False when it has none)."""
    n = len(np.asarray(g["labels"]).reshape(-1))
    return np.asarray(g.get("difficult", np.zeros(n, bool)), bool).reshape(-1)


def per_image(gts: Sequence[dict], preds: Sequence[dict]) -> list[dict]:
    """``preds`` with one entry per image: entries that share an ``image_id`` are joined (their boxes,
    scores and labels concatenated, in order), as COCO's results format, one detection per entry, treats
    them. Raises ValueError when two ground-truth entries share an ``image_id`` (the metrics could not
    tell their images apart). Every metric of this module reads its predictions through it."""
    seen: set = set()
    for g in gts:
        if g["image_id"] in seen:
            raise ValueError(f"ground truth: image_id {g['image_id']!r} is given twice; each image needs its own id")
        seen.add(g["image_id"])
    joined: dict = {}
    for p in preds:
        joined.setdefault(p["image_id"], []).append(p)
    out = []
    for iid, parts in joined.items():
        if len(parts) == 1:
            out.append(parts[0])
            continue
        out.append({**parts[0],
                    "boxes": np.concatenate([np.asarray(q["boxes"], np.float64).reshape(-1, 4) for q in parts]),
                    "scores": np.concatenate([np.asarray(q["scores"], np.float64).reshape(-1) for q in parts]),
                    "labels": np.concatenate([np.asarray(q["labels"]).reshape(-1) for q in parts])})
    return out


def _greedy_match(gt_boxes, pred_boxes, pred_scores, iou_thr: float,
                  gt_difficult=None) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """(tp, ignored, n_gt, order) of one image+class: ``order`` sorts the predictions by descending score,
    ``tp`` / ``ignored`` flag them in that order, ``n_gt`` counts the ground truth that is not difficult.

    Each prediction, best score first, takes the not yet taken ground-truth box it overlaps most if that
    IoU is >= ``iou_thr`` (a true positive), else it is a false positive. With ``gt_difficult`` (Pascal
    VOC's flag) only the other boxes can be taken and are counted; a prediction that takes none but
    overlaps a difficult box at >= ``iou_thr`` is ignored (neither true nor false positive).
    """
    order = np.argsort(-np.asarray(pred_scores), kind="stable")
    tp = np.zeros(len(order), dtype=bool)
    gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    hard = np.zeros(len(gt_boxes), bool) if gt_difficult is None else np.asarray(gt_difficult, bool).reshape(-1)
    ignored = np.zeros(len(order), dtype=bool)
    n_gt = int((~hard).sum())
    if len(gt_boxes) and len(order):
        iou = box_iou(np.asarray(pred_boxes)[order], gt_boxes)
        taken = hard.copy()
        for i in range(len(order)):
            cand = np.where(~taken, iou[i], -1.0)
            j = int(np.argmax(cand))
            if cand[j] >= iou_thr:
                taken[j] = True
                tp[i] = True
            elif hard.any() and iou[i][hard].max() >= iou_thr:
                ignored[i] = True
    return tp, ignored, n_gt, order


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """PASCAL VOC 2010+ all-point interpolated AP of a PR curve (recall ascending)."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def voc_pr(gts: Sequence[dict], preds: Sequence[dict], label: int, iou_thr: float = 0.5):
    """(recall, precision, scores, n_gt) of class ``label`` over the dataset, VOC matching.

    Ground-truth entries may carry ``"difficult"`` flags: those boxes are not counted, and a detection
    that matches no ordinary box but overlaps a difficult one at >= ``iou_thr`` is ignored. (The VOC
    devkit looks only at each detection's single best box; like pycocotools, this prefers a free
    ordinary box.)"""
    pmap = {p["image_id"]: p for p in per_image(gts, preds)}
    flags, scores, n_gt = [], [], 0
    for g in gts:
        gl = np.asarray(g["labels"]).reshape(-1)
        gb = np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4)[gl == label]
        gd = difficult_flags(g)[gl == label]
        p = pmap.get(g["image_id"])
        if p is not None and len(p["labels"]):
            pl = np.asarray(p["labels"]).reshape(-1)
            pb = np.asarray(p["boxes"], dtype=np.float64).reshape(-1, 4)[pl == label]
            ps = np.asarray(p["scores"], dtype=np.float64).reshape(-1)[pl == label]
        else:
            pb, ps = np.zeros((0, 4)), np.zeros(0)
        tp, ign, ng, order = _greedy_match(gb, pb, ps, iou_thr, gt_difficult=gd)
        n_gt += ng
        flags.append(tp[~ign])
        scores.append(ps[order][~ign])
    flags = np.concatenate(flags) if flags else np.zeros(0, bool)
    scores = np.concatenate(scores) if scores else np.zeros(0)
    order = np.argsort(-scores, kind="stable")
    flags, scores = flags[order], scores[order]
    ctp = np.cumsum(flags)
    cfp = np.cumsum(~flags)
    recall = ctp / max(1, n_gt)
    precision = ctp / np.maximum(1, ctp + cfp)
    return recall, precision, scores, n_gt


def _coco_eval(gts, preds, class_names, max_detections: int):
    """Run COCOeval at IoU {0.25, 0.50, ..., 0.95}; returns the precision array [T, R, K, A] (A: the area
    ranges all, small, medium, large; maxDets last)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    cat_ids = sorted(class_names)
    images, anns = [], []
    id_of = {}
    for i, g in enumerate(gts):
        id_of[g["image_id"]] = i + 1
        images.append({"id": i + 1, "width": int(g["width"]), "height": int(g["height"]),
                       "file_name": str(g["image_id"])})
        labels = np.asarray(g["labels"]).reshape(-1)
        for b, lab, d in zip(np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4), labels, difficult_flags(g)):
            w, h = float(b[2] - b[0]), float(b[3] - b[1])
            # a difficult box is a COCO crowd region: not counted, detections on it ignored
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": int(lab),
                         "bbox": [float(b[0]), float(b[1]), w, h], "area": w * h, "iscrowd": int(d)})
    dets = []
    for p in preds:
        iid = id_of.get(p["image_id"])
        if iid is None:
            continue
        for b, s, lab in zip(np.asarray(p["boxes"], dtype=np.float64).reshape(-1, 4),
                             np.asarray(p["scores"]).reshape(-1), np.asarray(p["labels"]).reshape(-1)):
            dets.append({"image_id": iid, "category_id": int(lab), "score": float(s),
                         "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]})
    coco = COCO()
    coco.dataset = {"images": images, "annotations": anns,
                    "categories": [{"id": c, "name": class_names[c]} for c in cat_ids]}
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
        if not dets:  # nothing detected: precision 0 where a class has GT, -1 (undefined) where it has none
            has_gt = np.array([any(a["category_id"] == c for a in anns) for c in cat_ids])
            has_gt = np.array([[any(a["category_id"] == c and not a["iscrowd"] and _in_range(a["area"], r)
                                    for a in anns) for r in ("all",) + SIZES] for c in cat_ids])  # [K, A]
            out = np.full((len(IOU_THRESHOLDS), 101, len(cat_ids), 1 + len(SIZES)), -1.0)
            out[:, :, has_gt] = 0.0
            return out
        dt = coco.loadRes(dets)
        ev = COCOeval(coco, dt, "bbox")
        ev.params.iouThrs = IOU_THRESHOLDS.copy()
        ev.params.maxDets = sorted({1, 10, int(max_detections)})  # COCOeval sorts them itself
        ev.params.catIds = cat_ids
        ev.evaluate()
        ev.accumulate()
    # precision: [T, R, K, A, M]; areas all / small / medium / large (COCOeval's defaults), M: the maxDets
    assert ev.params.areaRngLbl == ["all", *SIZES]
    return ev.eval["precision"][:, :, :, :, list(ev.params.maxDets).index(int(max_detections))]


def _in_range(area: float, size: str) -> bool:
    """COCOeval's test of an area against a range (both ends inclusive)."""
    lo, hi = (0.0, 1e10) if size == "all" else SIZE_AREAS[size]
    return lo <= area <= hi


def _ap(prec_tr: np.ndarray) -> float | None:
    """Mean over recall thresholds (and any leading axes) of valid (> -1) precision, None if no GT."""
    v = prec_tr[prec_tr > -1]
    return float(v.mean()) if v.size else None


def _mean(vals) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


def _detections_above(p: dict | None, min_score: float | dict[int, float] | None):
    """(labels, scores, boxes) of a prediction entry (None: no detections), keeping those at or above their
    floor: one score, one per label (a label it does not name: 0), or None (every detection)."""
    if p is None:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4))
    labels = np.asarray(p["labels"]).reshape(-1)
    scores = np.asarray(p["scores"], dtype=np.float64).reshape(-1)
    boxes = np.asarray(p["boxes"], dtype=np.float64).reshape(-1, 4)
    if min_score is None:
        return labels, scores, boxes
    if isinstance(min_score, dict):
        keep = scores >= np.array([min_score.get(int(lab), 0.0) for lab in labels], np.float64).reshape(-1)
    else:
        keep = scores >= float(min_score)
    return labels[keep], scores[keep], boxes[keep]


def _floor_names(min_score: float | dict[int, float], class_names: dict[int, str]):
    """A score floor as reported: {class name: score} or the one score."""
    if isinstance(min_score, dict):
        return {class_names.get(int(k), str(k)): float(v) for k, v in min_score.items()}
    return float(min_score)


def relaxed_overlap(gts, preds, thresholds: dict[int, float] | None = SCORE_THRESHOLDS) -> dict:
    """The spec's relaxed-IoU diagnosis over predictions at or above the deployment thresholds."""
    preds = per_image(gts, preds)
    gmap = {g["image_id"]: g for g in gts}
    n = hit_same = hit_any = 0
    tp50 = 0
    tp_scores: dict[int, list[float]] = {int(k): [] for k in (thresholds or {})}  # every label, found or not
    n_gt = sum(len(np.asarray(g["labels"]).reshape(-1)) for g in gts)
    for p in preds:
        g = gmap.get(p["image_id"])
        if g is None:
            continue
        pl, ps, pb = _detections_above(p, thresholds or None)
        gl = np.asarray(g["labels"]).reshape(-1)
        gb = np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4)
        n += len(pl)
        if len(pl) == 0 or len(gl) == 0:
            continue
        iou = box_iou(pb, gb)
        same = pl[:, None] == gl[None, :]
        hit_any += int((iou.max(axis=1) >= 0.25).sum())
        hit_same += int((np.where(same, iou, 0.0).max(axis=1) >= 0.25).sum())
        for lab in np.unique(pl):
            tp, _ign, _n, order = _greedy_match(gb[gl == lab], pb[pl == lab], ps[pl == lab], 0.5)
            tp50 += int(tp.sum())
            tp_scores.setdefault(int(lab), []).extend(ps[pl == lab][order][tp].tolist())
    return {"num_pred": n, "fraction_pred_iou25": hit_same / n if n else None,
            "fraction_pred_iou25_any_class": hit_any / n if n else None,
            "precision50": tp50 / n if n else None, "recall50": tp50 / n_gt if n_gt else None,
            "thresholds": {str(k): v for k, v in (thresholds or {}).items()},
            "tp_confidence": {str(k): _spread(v) for k, v in sorted(tp_scores.items())}}


def operating_points(recall: np.ndarray, precision: np.ndarray, scores: np.ndarray, deployed: float | None,
                     precision_target: float = 0.9, recall_target: float = 0.95) -> dict:
    """Score thresholds of one class from its VOC PR curve (:func:`voc_pr`: detections sorted by score,
    recall and precision after each), the figures a deployment picks a threshold from:

    - ``at_deployment``: precision and recall of the detections at or above ``deployed``;
    - ``best_f1``: the threshold of the highest F1 = 2PR / (P + R), with its P, R and F1;
    - ``precision_<target>``: the lowest threshold whose detections reach ``precision_target``, and its
      recall (None when no threshold does);
    - ``recall_<target>``: the highest threshold whose detections reach ``recall_target``, and its
      precision (None when the curve never gets there).

    A threshold here is a detection's score: keeping every detection at or above it gives the point."""
    out: dict = {"at_deployment": None, "best_f1": None, f"precision_{precision_target:g}": None,
                 f"recall_{recall_target:g}": None}
    if not len(scores):
        return out
    # the point of a threshold is the last detection with that score (ties come together)
    last = np.r_[scores[1:] != scores[:-1], True]
    r, pr, sc = recall[last], precision[last], scores[last]
    f1 = np.where(r + pr > 0, 2 * pr * r / np.maximum(r + pr, 1e-12), 0.0)
    i = int(np.argmax(f1))
    out["best_f1"] = {"score": float(sc[i]), "precision": float(pr[i]), "recall": float(r[i]), "f1": float(f1[i])}
    if deployed is not None:
        k = np.where(sc >= deployed)[0]
        out["at_deployment"] = ({"score": float(deployed), "precision": float(pr[k[-1]]), "recall": float(r[k[-1]])}
                                if len(k) else {"score": float(deployed), "precision": None, "recall": 0.0})
    ok = np.where(pr >= precision_target)[0]
    if len(ok):
        j = ok[-1]
        out[f"precision_{precision_target:g}"] = {"score": float(sc[j]), "recall": float(r[j])}
    ok = np.where(r >= recall_target)[0]
    if len(ok):
        j = ok[0]
        out[f"recall_{recall_target:g}"] = {"score": float(sc[j]), "precision": float(pr[j])}
    return out


def _spread(scores: list[float]) -> dict:
    """Count, min, 5th percentile, median, 95th percentile and max of a list of scores."""
    v = np.asarray(scores, np.float64)
    if not v.size:  # the same keys as for a class with scores, so that a reader never misses one
        return {"num": 0, "min": None, "p05": None, "median": None, "p95": None, "max": None}
    q = np.percentile(v, [5, 50, 95])
    return {"num": int(v.size), "min": float(v.min()), "p05": float(q[0]), "median": float(q[1]),
            "p95": float(q[2]), "max": float(v.max())}


def _count_size(gts: Sequence[dict], label: int, size: str) -> int:
    """Ordinary (not difficult) ground-truth boxes of ``label`` whose area is in COCO's range ``size``."""
    n = 0
    for g in gts:
        b = np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4)
        keep = (np.asarray(g["labels"]).reshape(-1) == label) & ~difficult_flags(g)
        n += sum(_in_range(float(a), size) for a in ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[keep])
    return int(n)


def ranking_bound(gts: Sequence[dict], preds: Sequence[dict], class_names: dict[int, str] | None = None,
                  max_detections: int = 100, iou_thr: float = 0.5) -> dict:
    """The ``ranking_bound`` metrics of the module docstring: the recall ceiling of these detections per class
    and the COCO AP50 of their oracle re-ranking (pure; no files). Each image's detections of each class are
    first cut to their ``max_detections`` best by their own scores, as COCOeval's plain AP sees them."""
    if not np.isclose(IOU_THRESHOLDS, iou_thr).any():
        raise ValueError(f"ranking_bound: iou_thr {iou_thr} is not one of the evaluated IoU thresholds "
                         f"{IOU_THRESHOLDS.tolist()}")
    class_names = dict(class_names or CLASS_NAMES)
    cats = sorted(class_names)
    preds = per_image(gts, preds)
    gmap = {g["image_id"]: g for g in gts}
    n_gt = {c: 0 for c in cats}
    found = {c: 0 for c in cats}
    found_any = {c: 0 for c in cats}
    for g in gts:
        gl = np.asarray(g["labels"]).reshape(-1)[~difficult_flags(g)]
        for c in cats:
            n_gt[c] += int((gl == c).sum())
    cut = []
    for p in preds:
        ps = np.asarray(p["scores"], dtype=np.float64).reshape(-1)
        pl = np.asarray(p["labels"]).reshape(-1)
        top = np.sort(np.concatenate([np.where(pl == c)[0][np.argsort(-ps[pl == c], kind="stable")][:int(max_detections)]
                                      for c in np.unique(pl)] or [np.zeros(0, np.int64)]))
        cut.append({**p, "boxes": np.asarray(p["boxes"], dtype=np.float64).reshape(-1, 4)[top], "scores": ps[top],
                    "labels": pl[top]})
    all_scores = np.concatenate([p["scores"] for p in cut]) if cut else np.zeros(0)
    lift = float(all_scores.max() - all_scores.min() + 1.0) if all_scores.size else 1.0  # above every score
    reranked = []
    for p in cut:
        g = gmap.get(p["image_id"])
        pl, ps, pb = p["labels"], p["scores"], p["boxes"]
        good = np.zeros(len(pl), bool)
        if g is not None and len(pl):
            hard = difficult_flags(g)
            gl = np.asarray(g["labels"]).reshape(-1)
            gb = np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4)
            for c in cats:
                mine, theirs = np.where(pl == c)[0], gl == c
                if not len(mine) or not (theirs & ~hard).any():
                    continue
                # COCO's matching: by score, each detection takes the free ordinary box it overlaps most
                tp, _ign, _n, order = _greedy_match(gb[theirs], pb[mine], ps[mine], iou_thr, hard[theirs])
                good[mine[order[tp]]] = True
            ordinary = ~hard
            if ordinary.any():
                hit = box_iou(pb, gb[ordinary]) >= iou_thr  # [D, K ordinary]
                go = gl[ordinary]
                for c in cats:
                    found[c] += int((hit[pl == c][:, go == c]).any(axis=0).sum())
                    found_any[c] += int(hit[:, go == c].any(axis=0).sum())
        reranked.append({**p, "scores": np.where(good, ps + lift, ps)})
    prec = _coco_eval(gts, reranked, class_names, max_detections)[..., 0]
    t = int(np.where(np.isclose(IOU_THRESHOLDS, iou_thr))[0][0])
    per_class = {class_names[c]: {"AP50": _ap(prec[t, :, k]) if n_gt[c] else None}
                 for k, c in enumerate(cats)}
    return {"AP50": _mean(v["AP50"] for v in per_class.values()), "per_class": per_class,
            "recall_ceiling": {class_names[c]: found[c] / n_gt[c] if n_gt[c] else None for c in cats},
            "recall_ceiling_any_class": {class_names[c]: found_any[c] / n_gt[c] if n_gt[c] else None
                                         for c in cats},
            "iou": float(iou_thr)}


DIFFICULT_ROW = "difficult (any class)"  # error_shares' row of the difficult boxes when grouped by class
ERROR_OUTCOMES = ("right_class", "other_class_only", "loose_only", "missed", "difficult")  # error_shares' shares


def error_shares(gts: Sequence[dict], preds: Sequence[dict], groups: Sequence[Sequence] | None = None,
                 min_score: float | dict[int, float] = SCORE_THRESHOLDS, iou: float = 0.5,
                 class_names: dict[int, str] | None = None) -> dict:
    """What became of each ground-truth box, as shares of its group's boxes (pure; no files).

    A box is found with the ``right_class`` when a detection of its class at or above ``min_score`` (one
    score, or one per label: by default the deployment thresholds, rice 0.25 and weed 0.15) overlaps it
    at IoU >= ``iou``; else found as the ``other_class_only``, when a detection of another class does; else
    found ``loose_only``, when some detection overlaps it at IoU in [0.25, ``iou``); else ``missed``. The
    four shares add up to 1. ``difficult`` is the share of the group's boxes that are difficult. Boxes
    are not matched one to one: this is about each plant, not each detection (precision is in
    ``relaxed``). For a sprayer, rice ``other_class_only`` is the rice the veto would not see.

    ``groups``: per ground-truth entry, one group name per box (boxes past the end of a list are not
    counted); default: the class name, difficult boxes in a row of their own (``DIFFICULT_ROW``).
    Returns ``{group: {boxes, right_class, other_class_only, loose_only, missed, difficult, min_score}}``,
    groups sorted.
    """
    counts = _error_counts(gts, preds, groups, min_score, iou, class_names)
    floor_out = _floor_names(min_score, dict(class_names or CLASS_NAMES))
    return {k: {"boxes": c["boxes"], **{o: c[o] / c["boxes"] for o in ERROR_OUTCOMES}, "min_score": floor_out}
            for k, c in counts.items()}


def box_outcomes(g: dict, p: dict | None, min_score: float | dict[int, float] = SCORE_THRESHOLDS,
                 iou: float = 0.5) -> np.ndarray:
    """What became of each ground-truth box of one image (pure): ``right_class``, ``other_class_only``,
    ``loose_only`` or ``missed``, one string per box of ``g`` in its order, by the rules of
    :func:`error_shares` (difficult boxes get an outcome too; that function counts them in a row of their
    own). ``p``: the image's prediction entry, None for no detections."""
    gl = np.asarray(g["labels"]).reshape(-1)
    gb = np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4)
    pl, _, pb = _detections_above(p, min_score)
    m = box_iou(gb, pb)  # [K, D]
    out = np.empty(len(gl), dtype=object)
    for i, lab in enumerate(gl):
        same, other = m[i][pl == lab], m[i][pl != lab]
        if same.size and same.max() >= iou:
            out[i] = "right_class"
        elif other.size and other.max() >= iou:
            out[i] = "other_class_only"
        elif m.shape[1] == 0 or m[i].max() < min(0.25, iou):
            out[i] = "missed"
        else:
            out[i] = "loose_only"
    return out


def _error_counts(gts: Sequence[dict], preds: Sequence[dict], groups: Sequence[Sequence] | None,
                  min_score: float | dict[int, float], iou: float, class_names: dict[int, str] | None) -> dict:
    """:func:`error_shares` as counts: ``{group: {boxes, right_class, other_class_only, loose_only, missed,
    difficult}}`` (ints), groups sorted."""
    class_names = dict(class_names or CLASS_NAMES)
    pmap = {p["image_id"]: p for p in per_image(gts, preds)}
    rows: dict = {}
    for k, g in enumerate(gts):
        gl = np.asarray(g["labels"]).reshape(-1)
        hard = difficult_flags(g)
        names = (groups[k] if groups is not None else
                 [DIFFICULT_ROW if hard[i] else class_names.get(int(lab), str(lab)) for i, lab in enumerate(gl)])
        outcome = box_outcomes(g, pmap.get(g["image_id"]), min_score, iou)
        for i, name in enumerate(names):
            r = rows.setdefault(name, dict.fromkeys(("boxes",) + ERROR_OUTCOMES, 0))
            r["boxes"] += 1
            r[outcome[i]] += 1
            r["difficult"] += int(hard[i])
    return dict(sorted(rows.items()))


def _best_iou(boxes: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Each box's highest IoU with any of ``others`` (0 when there are none)."""
    m = box_iou(boxes, others)
    return m.max(axis=1) if m.shape[1] else np.zeros(len(boxes))


DETECTION_KINDS = ("true", "duplicate", "on_difficult", "other_class", "loose", "loose_other_class", "background")


def detection_shares(gts: Sequence[dict], preds: Sequence[dict],
                     min_score: float | dict[int, float] = SCORE_THRESHOLDS, iou: float = 0.5,
                     class_names: dict[int, str] | None = None) -> dict:
    """What each detection at or above ``min_score`` is, as shares of its class's detections (pure): the
    precision side of :func:`error_shares`, as error-analysis tools such as TIDE split it.

    Per image and class the detections take ground-truth boxes as COCO and VOC match them (by score, the
    free ordinary box of their class they overlap most at IoU >= ``iou``): those are ``true``. Each other
    one is, in this order: a ``duplicate`` (IoU >= ``iou`` with an ordinary box of its class that another
    detection took), ``on_difficult`` (with a difficult box of its class: ignored by AP), ``other_class``
    (IoU >= ``iou`` with a box of the other class: a rice plant boxed as weed, or the reverse),
    ``loose`` (a box of its class at IoU 0.25 to ``iou``), ``loose_other_class`` (the same with the other
    class), or ``background``. The shares add up to 1. For a sprayer, weed ``other_class`` are the weed
    boxes on rice that the rice veto has to catch.

    Returns ``{class name: {detections, <kind>: share, ..., min_score}}`` for every class of
    ``class_names``; a class without detections has ``detections`` 0 and every share None, so that a
    reader finds the same keys for any model.
    """
    names = dict(class_names or CLASS_NAMES)
    floor_out = _floor_names(min_score, names)
    counts = _detection_counts(gts, preds, min_score, iou, class_names)
    out = {}
    for name in sorted(set(names.values()) | set(counts)):
        row = counts.get(name) or dict.fromkeys(DETECTION_KINDS, 0)
        n = sum(row.values())
        out[name] = {"detections": n, **{k: (v / n if n else None) for k, v in row.items()}, "min_score": floor_out}
    return out


def detection_kinds(g: dict, p: dict | None, min_score: float | dict[int, float] = SCORE_THRESHOLDS,
                    iou: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What each detection of one image at or above ``min_score`` is (pure): (labels, scores, boxes, kinds)
    of the kept detections in their given order, ``kinds`` one of :data:`DETECTION_KINDS` each, by the
    rules of :func:`detection_shares`. ``p``: the image's prediction entry, None for no detections."""
    pl, ps, pb = _detections_above(p, min_score)
    gl = np.asarray(g["labels"]).reshape(-1)
    gb = np.asarray(g["boxes"], dtype=np.float64).reshape(-1, 4)
    hard = difficult_flags(g)
    kinds = np.empty(len(pl), dtype=object)
    for c in np.unique(pl):
        idx = np.flatnonzero(pl == c)
        same, other = gl == c, gl != c
        tp, ign, _n, order = _greedy_match(gb[same], pb[idx], ps[idx], iou, hard[same])
        b = pb[idx][order]
        ordinary, any_same, best_other = (_best_iou(b, gb[m]) for m in (same & ~hard, same, other))
        kinds[idx[order]] = np.select([tp, ordinary >= iou, ign, best_other >= iou, any_same >= 0.25,
                                       best_other >= 0.25], list(DETECTION_KINDS[:6]), default="background")
    return pl, ps, pb, kinds


def _detection_counts(gts: Sequence[dict], preds: Sequence[dict], min_score: float | dict[int, float], iou: float,
                      class_names: dict[int, str] | None) -> dict:
    """:func:`detection_shares` as counts: ``{class name: {<kind>: count}}``, classes sorted."""
    class_names = dict(class_names or CLASS_NAMES)
    gmap = {g["image_id"]: g for g in gts}
    counts: dict = {}
    for p in per_image(gts, preds):
        g = gmap.get(p["image_id"])
        if g is None:
            continue
        pl, _, _, kinds = detection_kinds(g, p, min_score, iou)
        for c in np.unique(pl):
            row = counts.setdefault(class_names.get(int(c), str(int(c))), dict.fromkeys(DETECTION_KINDS, 0))
            for k in kinds[pl == c]:
                row[k] += 1
    return dict(sorted(counts.items()))


PER_IMAGE_COLUMNS = ("image_id", "file", "boxes", "found", "other_class_only", "loose_only", "missed",
                     "rice_only_as_weed", "detections", "false_detections", "uncertainty")


def per_image_rows(gts: Sequence[dict], preds: Sequence[dict], min_score: float | dict[int, float] = SCORE_THRESHOLDS,
                   files: Sequence[str] | None = None) -> list[dict]:
    """One row per ground-truth image (``PER_IMAGE_COLUMNS``): its ordinary boxes and what became of them
    (:func:`error_shares`, counted), how many of its rice plants carry only a weed box, its detections at
    ``min_score`` and how many of them are not true (:func:`detection_shares`), and the ``uncertainty`` of
    those detections that ``agrinav detect --rank`` ranks frames by (:mod:`agrinav.perception.uncertainty`).
    For finding the frames a model fails on; ``files``: each image's file, in the order of ``gts``."""
    pmap = {p["image_id"]: p for p in per_image(gts, preds)}
    rows = []
    for k, g in enumerate(gts):
        p = pmap.get(g["image_id"]) or {"image_id": g["image_id"], "boxes": np.zeros((0, 4)), "scores": np.zeros(0),
                                        "labels": np.zeros(0, np.int64)}
        e = _error_counts([g], [p], None, min_score, 0.5, None)
        d = _detection_counts([g], [p], min_score, 0.5, None)
        count = {key: sum(v[key] for name, v in e.items() if name != DIFFICULT_ROW)
                 for key in ("boxes", "right_class", "other_class_only", "loose_only", "missed")}
        rice = e.get(CLASS_NAMES[RICE])
        dets = sum(sum(v.values()) for v in d.values())
        _, kept_scores, _ = _detections_above(p, min_score)
        rows.append({"image_id": g["image_id"], "file": files[k] if files else "", "boxes": count["boxes"],
                     "found": count["right_class"], "other_class_only": count["other_class_only"],
                     "loose_only": count["loose_only"], "missed": count["missed"],
                     "rice_only_as_weed": rice["other_class_only"] if rice else 0,
                     "detections": dets,
                     "false_detections": dets - sum(v["true"] + v["on_difficult"] for v in d.values()),
                     "uncertainty": frame_entropy(kept_scores)})
    return rows


def error_count(row: dict) -> int:
    """A frame's errors in a ``per_image.csv`` row: its plants not found with the right class plus its
    detections that are not true."""
    return sum(int(row[k]) for k in ("other_class_only", "loose_only", "missed", "false_detections"))


def labelling_rank(rows: Sequence[dict], top: float = 0.1) -> dict | None:
    """How well ``agrinav detect --rank``'s uncertainty (no ground truth needed) finds the frames with
    errors, on a labelled set (``per_image.csv``'s rows).

    ``spearman``: the rank correlation of each frame's ``uncertainty`` with its :func:`error_count`
    (scipy; None where either is the same in every frame). ``errors_in_top``: the share of all errors
    in the ``top_frames`` frames ranked most uncertain, ``top`` (about 10 %) of the ``frames``; a random
    order takes ``top`` of them, and ``best``, the share in the frames with the most errors, is the
    most any order takes. ``by_detections``: the same two for a ranking by the number of detections
    alone, the baseline the uncertainty has to beat (crowded frames hold more of both). A ranking that
    is the same for every frame (a model that detects nothing scores 0 everywhere) ranks nothing: its
    two figures are None. Returns None below 10 frames or without any error."""
    from scipy.stats import spearmanr

    if len(rows) < 10:
        return None
    errs = np.array([error_count(r) for r in rows], np.float64)
    if errs.sum() == 0:
        return None
    k = max(1, int(top * len(rows) + 0.5))

    def score(v: np.ndarray) -> dict:
        if np.ptp(v) == 0:
            return {"spearman": None, "errors_in_top": None}
        order = np.argsort(-v, kind="stable")
        rho = spearmanr(v, errs).statistic if np.ptp(errs) else None
        return {"spearman": None if rho is None or not np.isfinite(rho) else round(float(rho), 4),
                "errors_in_top": round(float(errs[order[:k]].sum() / errs.sum()), 4)}

    unc = np.array([float(r["uncertainty"]) for r in rows])
    dets = np.array([float(r["detections"]) for r in rows])
    return {**score(unc), "top_frames": k, "top": round(k / len(rows), 4), "frames": len(rows),
            "best": round(float(np.sort(errs)[::-1][:k].sum() / errs.sum()), 4), "by_detections": score(dets)}


def compute_metrics(gts: Sequence[dict], preds: Sequence[dict], class_names: dict[int, str] | None = None,
                    max_detections: int = 100, with_ranking_bound: bool = False) -> dict:
    """All metrics of the module docstring for one dataset (pure; no files) except ``errors`` and
    ``detections`` (:func:`path_outcomes`); ``with_ranking_bound``: add the ``ranking_bound`` entry (a second
    COCOeval run)."""
    class_names = dict(class_names or CLASS_NAMES)
    cats = sorted(class_names)
    preds = per_image(gts, preds)
    prec_a = _coco_eval(gts, preds, class_names, max_detections)  # [T, R, K, A]
    prec = prec_a[..., 0]  # area "all"
    t25 = 0
    t50 = int(np.where(np.isclose(IOU_THRESHOLDS, 0.5))[0][0])
    t75 = int(np.where(np.isclose(IOU_THRESHOLDS, 0.75))[0][0])
    coco_t = slice(1, len(IOU_THRESHOLDS))  # 0.50:0.95
    per_class = {}
    for k, c in enumerate(cats):
        rec, pr, sc, n_gt = voc_pr(gts, preds, c, 0.5)
        n_pred = sum(int((np.asarray(p["labels"]).reshape(-1) == c).sum()) for p in preds)
        # COCOeval reports -1 for a class without GT; AP over [.5:.95] = mean over thresholds of per-threshold AP
        ap_t = [_ap(prec[t, :, k]) for t in range(coco_t.start, coco_t.stop)]
        per_class[class_names[c]] = {
            "AP": _mean(ap_t) if n_gt else None,
            "AP50": _ap(prec[t50, :, k]) if n_gt else None,
            "AP75": _ap(prec[t75, :, k]) if n_gt else None,
            "AP25": _ap(prec[t25, :, k]) if n_gt else None,
            "AP50_voc": voc_ap(rec, pr) if n_gt else None,
            "num_gt": int(n_gt),
            "num_difficult": sum(int((np.asarray(g["labels"]).reshape(-1)[difficult_flags(g)] == c).sum()) for g in gts),
            "num_pred": int(n_pred),
            "by_size": {z: {"AP50": _ap(prec_a[t50, :, k, 1 + j]), "num_gt": _count_size(gts, c, z)}
                        for j, z in enumerate(SIZES)},
            "operating_points": operating_points(rec, pr, sc, SCORE_THRESHOLDS.get(c)) if n_gt else None,
        }
    out = {
        "AP": _mean(v["AP"] for v in per_class.values()),
        "AP50": _mean(v["AP50"] for v in per_class.values()),
        "AP75": _mean(v["AP75"] for v in per_class.values()),
        "AP25": _mean(v["AP25"] for v in per_class.values()),
        "mAP50_voc": _mean(v["AP50_voc"] for v in per_class.values()),
        "by_size": {z: {"AP": _mean(_mean(_ap(prec_a[t, :, k, 1 + j]) for t in range(coco_t.start, coco_t.stop))
                                    for k in range(len(cats))),
                        "AP50": _mean(_ap(prec_a[t50, :, k, 1 + j]) for k in range(len(cats))),
                        "num_gt": sum(_count_size(gts, c, z) for c in cats)} for j, z in enumerate(SIZES)},
        "per_class": per_class,
        "relaxed": relaxed_overlap(gts, preds),
        "num_images": len(gts),
        "max_detections": int(max_detections),
    }
    if with_ranking_bound:
        out["ranking_bound"] = ranking_bound(gts, preds, class_names, max_detections)
    return out


# ------------------------------------------------------------------------------------------ model runs


def ground_truth(datasets: Sequence) -> list[dict]:
    """Ground-truth entries (original image pixels) of one or more DetectionDatasets."""
    out = []
    for k, ds in enumerate(datasets):
        for s in ds.samples:
            out.append({"image_id": f"{k}:{s.image_id}", "width": int(s.width), "height": int(s.height),
                        "boxes": np.asarray(s.boxes, dtype=np.float64).reshape(-1, 4),
                        "labels": np.asarray(s.labels, dtype=np.int64).reshape(-1),
                        "difficult": np.asarray(s.difficult, bool).reshape(-1)})
    return out


def predict_datasets(predictor, datasets: Sequence, size: int, batch_size: int = 4,
                     progress: bool = False, desc: str = "eval", tiles=None, merges: Sequence | None = None,
                     whole_frame: bool = True) -> list[dict]:
    """Run ``predictor(images[B,3,H,W]) -> list[{"boxes","scores","labels"}]`` (input pixels) over datasets.

    Boxes are scaled back to each image's original pixels (the data layer resizes without letterboxing).
    A predictor that returns a tuple of such lists (``Detector.multi_predictor``) gives a tuple of
    prediction lists, one per call.

    ``tiles`` (a :class:`~agrinav.perception.data.tiles.TileGrid`): the predictor runs on each image's
    tiles (and on the whole image with ``whole_frame``) and each image's boxes are merged
    (:mod:`agrinav.perception.tiling`); ``merges``: one ``(nms_iou, max_detections)`` per call.
    """
    if tiles is not None:
        return _predict_tiled_datasets(predictor, datasets, size, batch_size, progress, desc, tiles, merges,
                                       whole_frame)
    import torch
    from torch.utils.data import DataLoader

    from agrinav.perception import data as dl
    from agrinav.progress import bar

    collate = getattr(dl, "collate", None) or getattr(dl.TorchDetectionDataset, "collate")
    outs: list[list[dict]] | None = None
    multi = False
    for k, ds in enumerate(datasets):
        tds = dl.TorchDetectionDataset(ds, size=size, train=False, augment=False)
        loader = DataLoader(tds, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=0)
        n = 0
        for images, targets in bar(loader, f"{desc} {getattr(ds, 'name', k)}", progress):
            with torch.no_grad():
                res = predictor(images)
            multi = isinstance(res, tuple)
            calls = res if multi else (res,)
            if outs is None:
                outs = [[] for _ in calls]
            H, W = images.shape[-2:]
            for out, dets in zip(outs, calls):
                for t, d, j in zip(targets, dets, range(n, n + len(dets))):
                    out.append(_in_original_pixels(d, t, ds.samples[j], f"{k}:{ds.samples[j].image_id}", W, H))
            n += len(calls[0])
    outs = outs if outs is not None else [[]]
    return tuple(outs) if multi else outs[0]


def _predict_tiled_datasets(predictor, datasets, size, batch_size, progress, desc, tiles, merges, whole_frame):
    from agrinav.perception.tiling import merge_predictions, tiled_images

    if not merges:
        raise ValueError("tiled prediction needs (nms_iou, max_detections) for each call")
    outs = None
    for k, ds in enumerate(datasets):
        tiled = tiled_images(ds, tiles)
        on_tiles = predict_datasets(predictor, [tiled.tiles], size, batch_size, progress, f"{desc} (tiles {tiles})")
        # the whole frames join only images cut into several tiles (one tile is the whole image already)
        several = len(tiled.tiles) > len(ds)
        whole = predict_datasets(predictor, [ds], size, batch_size, progress, desc) if whole_frame and several else None
        calls = on_tiles if isinstance(on_tiles, tuple) else (on_tiles,)
        wholes = (whole if isinstance(whole, tuple) else (whole,)) if whole is not None else (None,) * len(calls)
        if len(merges) != len(calls):
            raise ValueError(f"{len(merges)} merge settings for {len(calls)} calls")
        if outs is None:
            outs = [[] for _ in calls]
        for out, t, w, (iou, cap) in zip(outs, calls, wholes, merges):
            out.extend(merge_predictions(t, tiled, w, str(k), iou, cap, input_size=size))
    outs = outs if outs is not None else [[] for _ in merges]
    return tuple(outs) if len(outs) > 1 else outs[0]


def _in_original_pixels(d: dict, target: dict, sample, image_id: str, W: int, H: int) -> dict:
    """One image's detections (input pixels, tensors) as a prediction entry in its original pixels."""
    from agrinav.perception.detect import to_image_pixels

    return {"image_id": image_id, **to_image_pixels(d, (H, W), target.get("orig_size", (sample.height, sample.width)))}


def torch_predictor(model, device=None, score_threshold: float = 0.01, max_detections: int = 100,
                    nms_iou: float = NMS_IOU):
    """Callable running ``model`` then its ``postprocess`` with one low threshold for both classes."""
    import torch

    dev = torch.device(device) if device is not None else next(model.parameters()).device

    def run(images):
        model.eval()
        with torch.no_grad():
            outs = model(images.to(dev))
            return model.postprocess(outs, score_thresholds={label: score_threshold for label in CLASS_NAMES},
                                     nms_iou=nms_iou, max_detections=max_detections)

    return run


def evaluate_model(model, datasets, size: int | None = None, device=None, batch_size: int = 4,
                   score_threshold: float = 0.01, max_detections: int = 100, progress: bool = False,
                   predictor=None, with_ranking_bound: bool = False) -> tuple[dict, list[dict]]:
    """(metrics, predictions) of a Detector (or any ``predictor``) on one or more DetectionDatasets;
    ``with_ranking_bound`` as in :func:`compute_metrics`."""
    if not isinstance(datasets, (list, tuple)):
        datasets = [datasets]
    if size is None:
        size = getattr(model, "config", {}).get("input_size", 512)
    if isinstance(size, list):
        size = tuple(size)
    was_training = bool(getattr(model, "training", False))
    pred_fn = predictor or torch_predictor(model, device, score_threshold, max_detections)
    try:
        preds = predict_datasets(pred_fn, datasets, size, batch_size, progress)
    finally:
        if was_training:
            model.train()
    gts = ground_truth(datasets)
    return compute_metrics(gts, preds, CLASS_NAMES, max_detections, with_ranking_bound), preds


def path_predictions(det, datasets: Sequence, path: str = "spec", size: int | None = None, batch_size: int = 4,
                     progress: bool = False, also: dict | None = None, also_size: int | None = None,
                     tiles=None, whole_frame: bool = True):
    """The detections of ``det`` (a :class:`~agrinav.perception.detect.Detector`) on ``datasets`` as the
    deployment call named ``path`` returns them (:data:`DETECTION_PATHS`): its score floors, its cap after
    NMS, its candidate limit, the model's NMS overlap. Not the evaluation's: AP needs detections down to
    0.01, capped at 100 per image, which can cut boxes a deployment keeps.

    ``also``: a second call (a dict of ``Detector.batch_predictor``'s arguments, e.g. the evaluation's) at
    ``also_size``; then returns (its detections, the path's), from one forward pass per batch when both
    run at the same input size.

    ``tiles``, ``whole_frame``: each call runs tiled (:func:`predict_datasets`), merged at its own NMS
    overlap and cap."""
    size = size or det.input_size
    floors, cap, candidates = DETECTION_PATHS[path]
    call = {"score_threshold": floors, "max_detections": cap, "candidate_limit": candidates}

    def tiled(*calls):  # what a tiled call's merge needs: its NMS overlap and its cap
        if tiles is None:
            return {}
        merges = [(float(det.meta.get("nms_iou", NMS_IOU)) if c.get("nms_iou") is None else float(c["nms_iou"]),
                   int(c.get("max_detections", 100))) for c in calls]
        return {"tiles": tiles, "whole_frame": whole_frame, "merges": merges}

    if also is None:
        return predict_datasets(det.batch_predictor(**call), datasets, size, batch_size, progress,
                                desc=f"detecting as the {path} call", **tiled(call))
    if (also_size or size) == size:
        both = predict_datasets(det.multi_predictor(also, call), datasets, size, batch_size, progress,
                                **tiled(also, call))
        return both if isinstance(both, tuple) else ([], [])  # no image at all: nothing ran
    return (predict_datasets(det.batch_predictor(**also), datasets, also_size, batch_size, progress, **tiled(also)),
            predict_datasets(det.batch_predictor(**call), datasets, size, batch_size, progress,
                             desc=f"detecting as the {path} call", **tiled(call)))


def path_outcomes(gts: Sequence[dict], preds: Sequence[dict], path: str = "spec") -> dict:
    """``errors`` (:func:`error_shares`), ``detections`` (:func:`detection_shares`) and ``frames_at_limit``
    of :func:`path_predictions` at the floors of ``path``. ``frames_at_limit``: images whose output the
    call's limits cut or, for "spray", that the detection node's rule
    (:func:`~agrinav.perception.thresholds.detection_problem`) refuses, so that no nozzle opens in them:
    their figures describe boxes that path would not act on. A tiled image counts where one of its parts
    reached the cap (``parts_at_cap``, :func:`agrinav.perception.tiling.merge_tile_detections`)."""
    floors, cap, candidates = DETECTION_PATHS[path]
    at_limit = sum(1 for p in preds if detection_problem(p, cap, candidates) is not None or p.get("parts_at_cap"))
    return {"errors": error_shares(gts, preds, min_score=floors), "detections": detection_shares(gts, preds, floors),
            "frames_at_limit": at_limit}


# ------------------------------------------------------------------------------------------ outputs


def plot_pr_curves(gts, preds, path: Path, class_names: dict[int, str] | None = None) -> None:
    """Precision-recall curves per class at IoU 0.5 (solid) and 0.25 (dashed), VOC matching."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    class_names = dict(class_names or CLASS_NAMES)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    colors = {RICE: "tab:green", WEED: "tab:red"}
    for c, name in sorted(class_names.items()):
        for thr, style in ((0.5, "-"), (0.25, "--")):
            rec, pr, _, n_gt = voc_pr(gts, preds, c, thr)
            if n_gt == 0:
                continue
            ap = voc_ap(rec, pr)
            ax.plot(np.concatenate([[0], rec]), np.concatenate([[1], pr]), style, color=colors.get(c),
                    label=f"{name} IoU {thr:g} (AP {ap:.3f}, {n_gt} GT)")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # a set without any box draws no curve
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def floor_text(errors: dict) -> str:
    """The score floor of an :func:`error_shares` result as text: "rice 0.25, weed 0.15" or "0.3"."""
    if not errors:
        return "n/a"
    floor = next(iter(errors.values()))["min_score"]
    return ", ".join(f"{k} {v:g}" for k, v in floor.items()) if isinstance(floor, dict) else f"{floor:g}"


_OUTCOMES = (("right_class", "found, right class", "#2ca02c"), ("other_class_only", "only as the other class", "#d62728"),
             ("loose_only", "only loosely (IoU 0.25-0.5)", "#ff7f0e"), ("missed", "missed", "#7f7f7f"))


_KIND_COLOURS = {"true": ("true", "#2ca02c"), "duplicate": ("duplicate", "#9467bd"),
                 "on_difficult": ("on a difficult box", "#c5b0d5"), "other_class": ("on the other class", "#d62728"),
                 "loose": ("loose", "#ff7f0e"), "loose_other_class": ("loose on the other class", "#ffbb78"),
                 "background": ("background", "#7f7f7f")}


def _stacked(ax, table: dict, count: str, parts) -> None:
    """One horizontal stacked bar per row of ``table`` (rows with a zero ``count`` left out)."""
    rows = [k for k, v in table.items() if v[count]]
    left = np.zeros(len(rows))
    for key, label, colour in parts:
        share = np.array([table[r][key] for r in rows])
        ax.barh(range(len(rows)), share, left=left, color=colour, label=label)
        left += share
    ax.set_yticks(range(len(rows)), [f"{r} ({table[r][count]})" for r in rows])
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)


def plot_errors(errors: dict, path: Path, detections: dict | None = None, call: str = "") -> None:
    """errors.png: a stacked bar per row of :func:`error_shares` (its four outcomes, boxes counted) and,
    given ``detections``, one per class of :func:`detection_shares` below it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_err = max(1, sum(1 for v in errors.values() if v["boxes"]))
    n_det = sum(1 for v in (detections or {}).values() if v["detections"])
    heights = [0.6 * n_err + 1.2] + ([0.6 * n_det + 1.2] if n_det else [])
    fig, axes = plt.subplots(len(heights), 1, figsize=(9.5, sum(heights) + 0.3), squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    _stacked(axes[0, 0], errors, "boxes", _OUTCOMES)
    axes[0, 0].set_xlabel("share of the ground-truth boxes")
    axes[0, 0].set_title(f"what became of each box ({call + ' call: ' if call else ''}detections at score >= "
                         f"{floor_text(errors)}, IoU 0.5)", fontsize=9)
    if n_det:
        kinds = [(k, *_KIND_COLOURS[k]) for k in DETECTION_KINDS]
        _stacked(axes[1, 0], detections, "detections", kinds)
        axes[1, 0].set_xlabel("share of the detections")
        axes[1, 0].set_title("what each detection is", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _jsonable(o: Any):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    return o


def coco_detections(gts: Sequence[dict], preds: Sequence[dict]) -> list[dict]:
    """``preds`` in COCO's results format (``[{"image_id", "category_id", "bbox": [x, y, w, h], "score"}]``),
    image ids numbered 1, 2, ... in the order of ``gts`` (as :func:`agrinav.perception.data.write_coco`
    numbers a dataset's images), category ids our labels (1 rice, 2 weed)."""
    index = {g["image_id"]: i for i, g in enumerate(gts, start=1)}
    out = []
    for p in per_image(gts, preds):
        iid = index.get(p["image_id"])
        if iid is None:
            continue
        for b, sc, lab in zip(np.asarray(p["boxes"], dtype=np.float64).reshape(-1, 4),
                              np.asarray(p["scores"], dtype=np.float64).reshape(-1), np.asarray(p["labels"]).reshape(-1)):
            out.append({"image_id": iid, "category_id": int(lab), "score": float(sc),
                        "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]})
    return out


def write_metrics(out_dir: str | Path, doc: dict) -> Path:
    """``out_dir/metrics.json`` from a metrics dict (numpy values made plain)."""
    path = Path(out_dir) / "metrics.json"
    path.write_text(json.dumps(_jsonable(doc), indent=2))
    return path


def write_outputs(out_dir: str | Path, metrics: dict, gts, preds, extra: dict | None = None) -> Path:
    """metrics.json, pr_curves.png, errors.png and predictions.json under ``out_dir``; returns the metrics
    path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = dict(metrics)
    if extra:
        doc.update(extra)
    write_metrics(out, doc)
    plot_pr_curves(gts, preds, out / "pr_curves.png")
    if metrics.get("errors"):
        plot_errors(metrics["errors"], out / "errors.png", metrics.get("detections"), (extra or {}).get("outcomes", ""))
    elif (out / "errors.png").is_file():  # an earlier run's figure would describe this one wrongly
        (out / "errors.png").unlink()
    (out / "predictions.json").write_text(json.dumps(_jsonable([
        {"image_id": p["image_id"], "boxes": p["boxes"], "scores": p["scores"], "labels": p["labels"]}
        for p in preds])))
    return out / "metrics.json"


def _images_for_grid(ds, grid, skip_bad: bool, spec: str):
    """``(ds, skipped)``: ``ds`` without the images too small to cut into ``grid``'s tiles, each listed as
    ``{"file", "reason"}``; without ``skip_bad`` the first one is a TrainInputError naming it."""
    from agrinav.perception.data.tiles import tile_windows
    from agrinav.perception.train import TrainInputError

    keep, skipped = [], []
    for i, s in enumerate(ds.samples):
        try:
            tile_windows(s.width, s.height, grid)
            keep.append(i)
        except ValueError as e:
            where = s.source or str(s.image_id)
            if not skip_bad:
                raise TrainInputError(f"eval dataset {spec!r}: {where}: {e} (--skip-bad leaves such images out)") from None
            log.warning("skipping %s: %s", where, e)
            skipped.append({"file": where, "reason": str(e)})
    if skipped and not keep:
        raise TrainInputError(f"eval dataset {spec!r}: no image is large enough for the tile grid {grid} "
                              f"({len(skipped)} skipped)")
    return (ds if not skipped else ds.subset(keep, name=ds.name)), skipped


def run_eval(model_spec: str, dataset_spec: str, out_dir: str | Path, size: int | None = None,
             device: str = "auto", skip_bad: bool = False, batch_size: int = 4, score_threshold: float = 0.01,
             max_detections: int = 100, progress: bool = True, every_box: bool = False,
             pre_nms_top_k: int | None = None, class_map=None, nms_iou: float | None = None,
             outcomes: str = "spec", draw: int = 8, tiles: str | None = None, whole_frame: bool = True,
             tta: str | None = None) -> dict:
    """The ``eval`` command: load a model (path, "bundled" or an .onnx file) and a dataset, write outputs.

    ``outcomes``: the deployment call whose detections ``errors`` and ``detections`` describe, a name of
    :data:`DETECTION_PATHS` ("spec": the deployment thresholds rice 0.25 / weed 0.15, as ``agrinav
    detect``; "spray": the detection node's call, rice from 0.05, which is what its rice veto sees), at
    the model's own input size as a deployment runs it: a second post-processing of the same forward
    pass, or a second pass when ``size`` differs (:func:`path_predictions`).

    ``every_box``: score difficult boxes as ordinary ones (clear ``Sample.difficult``); ``pre_nms_top_k``:
    candidates kept before NMS per image (None: the model's default); ``nms_iou``: NMS overlap (None: the
    weights' saved value, the spec's 0.45); ``class_map``: ``{name: value}`` or
    ``["NAME=rice|weed|ignore", ...]`` for the dataset's unknown class names; ``draw``: how many of the
    images with the most errors to draw into ``worst/`` (:mod:`agrinav.perception.review`; 0: none);
    ``tiles``: a tile grid (``"2x2"``, ``"640px@0.25"``; :mod:`agrinav.perception.data.tiles`): every call
    runs on each image's tiles (and on the whole image with ``whole_frame``), merged per image
    (:mod:`agrinav.perception.tiling`), as ``agrinav detect --tiles`` runs; not with ``outcomes`` "spray":
    the spraying path's detection node does not tile. ``tta``: flip test-time augmentation ("hflip", "flips";
    :mod:`agrinav.perception.models.tta`) for every call, as ``agrinav detect --tta`` runs; not with
    ``outcomes`` "spray" either (the node runs one pass a frame)."""
    from agrinav.config import check_out_folder
    from agrinav.perception.data import parse_class_map
    from agrinav.perception.detect import DetectError, load_detector
    from agrinav.perception.tiling import tiles_option
    from agrinav.perception.train import open_checked, resolve_device

    check_out_folder(out_dir)  # before the work, not after it
    if draw:
        check_out_folder(Path(out_dir) / "worst", "--draw")
    if outcomes not in DETECTION_PATHS:
        raise ValueError(f"outcomes {outcomes!r}: must be one of {', '.join(DETECTION_PATHS)}")
    grid = tiles_option(tiles)
    if grid is not None and outcomes == "spray":
        raise DetectError("--tiles with --outcomes spray: the spraying path's detection node runs on whole "
                          "frames, so tiled figures would not describe it")
    if tta not in (None, "none") and outcomes == "spray":
        raise DetectError("--tta with --outcomes spray: the spraying path's detection node runs one pass a frame, "
                          "so figures with test-time augmentation would not describe it")
    dev = resolve_device(device)
    det = load_detector(model_spec, device=dev, tta=tta)  # a bad model file is named before the data is read
    if size:  # a size the model cannot take (a fixed ONNX graph's other sizes; one --tta cannot mirror), before the data
        det.check_size(size)
    ds, skipped = open_checked(dataset_spec, skip_bad, preflight=True, role="eval", keep_empty=True,
                               class_map=parse_class_map(class_map, "--class-map"), progress=progress)
    if grid is not None:  # an image too small for the grid: named here, or with skip_bad left out and listed
        ds, too_small = _images_for_grid(ds, grid, skip_bad, dataset_spec)
        skipped = skipped + too_small
    if every_box:
        for s in ds.samples:
            s.difficult = np.zeros(len(s.labels), bool)
    if not any(len(s.labels) for s in ds.samples):
        log.warning("%s: no ground-truth box is left to evaluate against (dropped: %s): every AP will be "
                    "n/a", dataset_spec, ds.report.summary())
    size = size or det.input_size
    # the evaluation's detections for AP, and what the deployment call itself returns (at the model's own
    # size) for the per-box and per-detection outcomes: one forward pass for both unless --size differs
    preds, path_preds = path_predictions(
        det, [ds], outcomes, None, batch_size, progress, also_size=size,
        also={"score_threshold": score_threshold, "max_detections": max_detections, "nms_iou": nms_iou,
              "candidate_limit": pre_nms_top_k}, tiles=grid, whole_frame=whole_frame)
    gts = ground_truth([ds])
    metrics = compute_metrics(gts, preds, CLASS_NAMES, max_detections, with_ranking_bound=True)
    outs = path_outcomes(gts, path_preds, outcomes)
    metrics.update(outs)
    if outs["frames_at_limit"]:
        cap, limit = DETECTION_PATHS[outcomes][1:]
        # for the spraying path such a frame is a frame without spray: worth a warning; for spec, a note
        if outcomes == "spray":
            log.warning("%d of %d images would be refused by the spraying path's detection node (%d detections "
                        "or more than %d candidates, or a malformed output): no nozzle opens in them",
                        outs["frames_at_limit"], len(gts), cap, limit)
        else:
            log.info("%d of %d images reached the %s call's cap of %d detections: boxes beyond it may be cut "
                     "there, as agrinav detect cuts them", outs["frames_at_limit"], len(gts), outcomes, cap)
    if score_threshold > min(SCORE_THRESHOLDS.values()):
        log.warning("--score-threshold %g is above a deployment threshold: the operating points at and below it "
                    "are not measured (their PR curve starts at %g)", score_threshold, score_threshold)
    extra = {"model": model_spec, "dataset": dataset_spec, "input_size": size,
             "score_threshold": score_threshold, "pre_nms_top_k": pre_nms_top_k,
             "nms_iou": float(det.meta.get("nms_iou", NMS_IOU)) if nms_iou is None else nms_iou, "skipped": skipped,
             "num_images_without_box": sum(1 for s in ds.samples if len(s.labels) == 0),
             "dropped": dict(ds.report.counts),
             "protocol": "every box counts" if every_box else "difficult boxes ignored",
             "outcomes": outcomes, "outcomes_input_size": det.input_size,
             "tiles": None if grid is None else {"grid": str(grid), "whole_frame": bool(whole_frame)},
             "tta": det.tta}
    rows = per_image_rows(gts, path_preds, DETECTION_PATHS[outcomes][0], [s.source for s in ds.samples])
    metrics["labelling_rank"] = labelling_rank(rows)
    write_outputs(out_dir, metrics, gts, preds, extra)
    (Path(out_dir) / "data_report.json").write_text(json.dumps(ds.report.to_dict(), indent=2))
    # the same ground truth and detections as COCO files, for pycocotools or any COCO tool (DETECTION.md)
    from agrinav.perception.data import write_coco

    write_coco(ds, Path(out_dir) / "coco" / "ground_truth.json", write_images=False)
    with open(Path(out_dir) / "per_image.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=PER_IMAGE_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (Path(out_dir) / "coco" / "detections.json").write_text(json.dumps(coco_detections(gts, preds)))
    # the drawings last: everything above is written even if one of them fails
    from agrinav.perception.review import clear_worst, save_worst

    worst = Path(out_dir) / "worst"
    clear_worst(worst)  # not mixed with an earlier run's
    if draw:
        drawn = save_worst(ds, gts, path_preds, rows, worst, draw, DETECTION_PATHS[outcomes][0], outcomes)
        extra["worst_images"] = [q.relative_to(out_dir).as_posix() for q in drawn]
        write_metrics(out_dir, {**metrics, **extra})
    return {**metrics, **extra}
