"""Colour-index baseline (ExG / ExGR), a pycocotools AP helper, and a colour-separability check.

Colour indices on RGB scaled to [0, 1] (spec eq. for ExGR; OWL's ExG - (1.4 r - g) is the same):

    ExG  = 2 G - R - B
    ExGR = 3 G - 2.4 R - B

Baseline detector (:func:`exgr_baseline`): index map -> threshold (Otsu on the index, floored at
``min_threshold``) -> morphological closing (joins the leaves of one plant) -> connected components
-> one box per component of at least ``min_area_frac`` of the image. Colour cannot tell rice from
weed, so

* ``mode="all_weed"`` labels every vegetation blob a weed (OWL's "everything green is a weed" - in
  AgriNav the rice veto would then have to come from elsewhere);
* ``mode="row"`` uses the known crop-row lines (synthetic ``meta["rows_px"]``, what the LiDAR row
  detector provides as ``/crop_row_state``): a blob whose reference point lies within
  ``row_band`` x (local row spacing) of a row centre line is rice, otherwise weed. Images without
  row lines fall back to ``all_weed``.

Score of a box: logistic of 4 x the blob's mean index value (greener -> more confident).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import math

import cv2
import numpy as np

from agrinav.config import check

from .sample import CLASS_NAMES, RICE, WEED, DetectionDataset

log = logging.getLogger("agrinav.perception.data.exgr")


def _unit(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = np.asarray(image, dtype=np.float32) / 255.0
    return f[..., 0], f[..., 1], f[..., 2]


def exg(image: np.ndarray) -> np.ndarray:
    """ExG = 2G - R - B on [0, 1] channels; H x W float32."""
    r, g, b = _unit(image)
    return 2.0 * g - r - b


def exgr(image: np.ndarray) -> np.ndarray:
    """ExGR = 3G - 2.4R - B on [0, 1] channels (spec); H x W float32."""
    r, g, b = _unit(image)
    return 3.0 * g - 2.4 * r - b


@dataclasses.dataclass
class ExGRBaselineParams:
    """Colour-index baseline settings."""

    index: str = "exgr"  # "exgr" (3G - 2.4R - B) or "exg" (2G - R - B)
    threshold: str = "otsu"  # "otsu" or a fixed index value as a string, e.g. "0.1"
    min_threshold: float = 0.0  # index floor for Otsu (vegetation must at least be greener than grey)
    close_frac: float = 0.012  # closing kernel size / min(H, W) (joins the leaves of a plant)
    min_area_frac: float = 0.0005  # drop components smaller than this fraction of the image
    row_band: float = 0.22  # mode "row": rice if distance to the row line < row_band x row spacing

    def validate(self) -> None:
        check(self.index in ("exgr", "exg"), "index", "must be exgr or exg")
        if self.threshold != "otsu":
            try:
                float(self.threshold)
            except ValueError:
                check(False, "threshold", "must be 'otsu' or a number")
        check(0 <= self.close_frac < 0.2, "close_frac", "must be in [0, 0.2)")
        check(0 <= self.min_area_frac < 0.5, "min_area_frac", "must be in [0, 0.5)")
        check(0 < self.row_band <= 0.5, "row_band", "must be in (0, 0.5]")


def vegetation_mask(image: np.ndarray, params: ExGRBaselineParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(mask bool H x W, index map) by the configured index and threshold."""
    p = params or ExGRBaselineParams()
    idx = exgr(image) if p.index == "exgr" else exg(image)
    if p.threshold == "otsu":
        lo, hi = -1.0, 1.5
        u8 = np.clip((idx - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
        t8, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        thr = max(lo + t8 / 255.0 * (hi - lo), p.min_threshold)
    else:
        thr = float(p.threshold)
    return idx > thr, idx


def _line_dist(pt: np.ndarray, lines: np.ndarray) -> np.ndarray:
    a, b = lines[:, 0], lines[:, 1]
    d = b - a
    n = np.hypot(d[:, 0], d[:, 1]) + 1e-9
    return np.abs(d[:, 0] * (pt[1] - a[:, 1]) - d[:, 1] * (pt[0] - a[:, 0])) / n


def detect_image(image: np.ndarray, meta: dict | None = None, mode: str = "all_weed",
                 params: ExGRBaselineParams | None = None) -> dict:
    """Baseline detections for one image: {"boxes" (D, 4), "scores" (D,), "labels" (D,)} numpy."""
    p = params or ExGRBaselineParams()
    H, W = image.shape[:2]
    mask, idx = vegetation_mask(image, p)
    k = max(1, int(round(p.close_frac * min(H, W))))
    if k > 1:
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, ker).astype(bool)
    n, lab, st, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    min_area = p.min_area_frac * H * W
    keep = [i for i in range(1, n) if st[i, cv2.CC_STAT_AREA] >= min_area]
    boxes = np.array([[st[i, 0], st[i, 1], st[i, 0] + st[i, 2], st[i, 1] + st[i, 3]] for i in keep],
                     np.float32).reshape(-1, 4)
    if keep:
        sums = np.bincount(lab.ravel(), weights=idx.ravel().astype(np.float64), minlength=n)
        means = sums[keep] / st[keep, cv2.CC_STAT_AREA]
        scores = (1.0 / (1.0 + np.exp(-4.0 * means))).astype(np.float32)
    else:
        scores = np.zeros(0, np.float32)
    labels = np.full(len(keep), WEED, np.int64)
    rows = (meta or {}).get("rows_px") or []
    if mode == "row" and len(rows) >= 1 and len(keep):
        lines = np.asarray(rows, np.float64).reshape(-1, 2, 2)
        oblique = (meta or {}).get("view") == "oblique"
        for j, b in enumerate(boxes):
            ref = np.array([(b[0] + b[2]) / 2, b[1] + (0.85 if oblique else 0.5) * (b[3] - b[1])])
            d = np.sort(_line_dist(ref, lines))
            spacing = (d[0] + d[1]) if len(d) > 1 else 2 * max(b[2] - b[0], b[3] - b[1])
            if d[0] < p.row_band * spacing:
                labels[j] = RICE
    elif mode not in ("all_weed", "row"):
        raise ValueError(f"mode must be all_weed or row, got {mode!r}")
    return {"boxes": boxes, "scores": scores, "labels": labels}


def exgr_baseline(dataset: DetectionDataset, mode: str = "all_weed",
                  params: ExGRBaselineParams | None = None) -> list[dict]:
    """Run :func:`detect_image` on every image of ``dataset`` (one dict per sample, same order)."""
    p = params or ExGRBaselineParams()
    p.validate()
    return [detect_image(dataset.load_image(i), dataset[i].meta, mode, p) for i in range(len(dataset))]


# --------------------------------------------------------------------------------------------
# COCO-style evaluation (pycocotools)
# --------------------------------------------------------------------------------------------


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def coco_evaluate(dataset: DetectionDataset, detections: list[dict], max_dets: int = 100,
                  scale: list[tuple[float, float]] | None = None) -> dict:
    """AP per class with pycocotools: {"AP50": {"rice", "weed"}, "AP": {...} (IoU .5:.95), "mAP50", "mAP"}.

    ``detections[i]`` belongs to ``dataset[i]``: {"boxes" (D, 4) xyxy, "scores" (D,), "labels" (D,)}
    as numpy arrays or tensors, in the sample's pixel coordinates; ``scale[i] = (sx, sy)`` divides
    boxes predicted on a resized input back to original pixels (x / sx, y / sy). A class without
    ground truth gets None. Boxes use COCO's [x, y, w, h] with w = x2 - x1 (no +1). Every ground-truth
    box counts, the difficult ones too (the detection target's protocol; ``agrinav eval`` without
    ``--every-box`` ignores them).
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(detections) != len(dataset):
        raise ValueError(f"{len(detections)} detection lists for {len(dataset)} images")
    images, gts, dts = [], [], []
    aid = 1
    for i, s in enumerate(dataset.samples):
        images.append({"id": i + 1, "width": int(s.width), "height": int(s.height)})
        for b, lab in zip(s.boxes.astype(float), s.labels):
            w, h = b[2] - b[0], b[3] - b[1]
            gts.append({"id": aid, "image_id": i + 1, "category_id": int(lab), "bbox": [b[0], b[1], w, h],
                        "area": w * h, "iscrowd": 0})
            aid += 1
        d = detections[i]
        boxes = _np(d["boxes"]).astype(float).reshape(-1, 4)
        if scale is not None:
            sx, sy = scale[i]
            boxes = boxes / np.array([sx, sy, sx, sy])
        for b, sc, lab in zip(boxes, _np(d["scores"]).astype(float).reshape(-1), _np(d["labels"]).reshape(-1)):
            dts.append({"image_id": i + 1, "category_id": int(lab), "score": float(sc),
                        "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]]})
    cats = [{"id": k, "name": v} for k, v in CLASS_NAMES.items()]
    out = {"AP50": {}, "AP": {}}
    have_gt = {k: any(g["category_id"] == k for g in gts) for k in CLASS_NAMES}
    if not dts:
        for k, v in CLASS_NAMES.items():
            out["AP50"][v] = 0.0 if have_gt[k] else None
            out["AP"][v] = 0.0 if have_gt[k] else None
    else:
        with contextlib.redirect_stdout(io.StringIO()):
            gt = COCO()
            gt.dataset = {"images": images, "annotations": gts, "categories": cats}
            gt.createIndex()
            dt = gt.loadRes(dts)
            ev = COCOeval(gt, dt, "bbox")
            ev.params.maxDets = [1, 10, int(max_dets)]
            ev.evaluate()
            ev.accumulate()
        prec = ev.eval["precision"]  # [T, R, K, A, M]
        for ki, k in enumerate(ev.params.catIds):
            name = CLASS_NAMES[k]
            if not have_gt[k]:
                out["AP50"][name] = out["AP"][name] = None
                continue
            p50 = prec[0, :, ki, 0, -1]
            pall = prec[:, :, ki, 0, -1]
            out["AP50"][name] = float(np.mean(p50[p50 > -1])) if np.any(p50 > -1) else 0.0
            out["AP"][name] = float(np.mean(pall[pall > -1])) if np.any(pall > -1) else 0.0
    vals50 = [v for v in out["AP50"].values() if v is not None]
    vals = [v for v in out["AP"].values() if v is not None]
    out["mAP50"] = float(np.mean(vals50)) if vals50 else None
    out["mAP"] = float(np.mean(vals)) if vals else None
    out["images"] = len(dataset)
    out["gt_boxes"] = {CLASS_NAMES[k]: sum(1 for g in gts if g["category_id"] == k) for k in CLASS_NAMES}
    out["detections"] = len(dts)
    return out


# --------------------------------------------------------------------------------------------
# Is colour alone enough?
# --------------------------------------------------------------------------------------------


def box_colour_features(dataset: DetectionDataset, params: ExGRBaselineParams | None = None,
                        max_images: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per ground-truth box: colour features of its vegetation pixels -> (X (N, 9), labels (N,)).

    Features: mean chromaticity r, g, b (channel / sum), mean and std of HSV hue, saturation, value.
    """
    p = params or ExGRBaselineParams()
    X, y = [], []
    n = len(dataset) if max_images is None else min(max_images, len(dataset))
    for i in range(n):
        img = dataset.load_image(i)
        mask, _ = vegetation_mask(img, p)
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
        f = img.astype(np.float32)
        chrom = f / (f.sum(axis=2, keepdims=True) + 1e-6)
        for b, lab in zip(dataset[i].boxes, dataset[i].labels):
            x1, y1, x2, y2 = (int(v) for v in (math.floor(b[0]), math.floor(b[1]), math.ceil(b[2]), math.ceil(b[3])))
            m = mask[y1:y2, x1:x2]
            if m.sum() < 3:
                continue
            c = chrom[y1:y2, x1:x2][m]
            h = hsv[y1:y2, x1:x2][m]
            X.append(np.concatenate([c.mean(0), h.mean(0), h.std(0)]))
            y.append(int(lab))
    return np.asarray(X, np.float64).reshape(-1, 9), np.asarray(y, np.int64)


def colour_separability(dataset: DetectionDataset, seed: int = 0, max_images: int | None = None) -> dict:
    """How well does box colour alone separate rice from weed? 5-fold CV of a logistic regression.

    Returns {"auc": ROC AUC (0.5 = chance, 1 = perfect), "balanced_accuracy", "boxes": {...}}.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.metrics import balanced_accuracy_score, roc_auc_score
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    X, y = box_colour_features(dataset, max_images=max_images)
    counts = {CLASS_NAMES[k]: int(np.sum(y == k)) for k in CLASS_NAMES}
    if min(counts.values()) < 5:
        return {"auc": None, "balanced_accuracy": None, "boxes": counts}
    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, class_weight="balanced"))
    cv = StratifiedKFold(5, shuffle=True, random_state=seed)
    prob = cross_val_predict(clf, X, (y == WEED).astype(int), cv=cv, method="predict_proba")[:, 1]
    return {"auc": float(roc_auc_score(y == WEED, prob)),
            "balanced_accuracy": float(balanced_accuracy_score(y == WEED, prob > 0.5)), "boxes": counts}
