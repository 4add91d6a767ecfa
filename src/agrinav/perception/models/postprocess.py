"""Inference post-processing shared by every detector (spec: per-class thresholds + NMS 0.45).

Per image, with class-column logits :math:`x` [N, C] and deltas [N, 4]:

1. :math:`s_{nc} = \\sigma(x_{nc})` (scores in [0, 1]); column c is label c + 1 (1 = rice, 2 = weed).
2. keep (anchor, class) pairs with :math:`s_{nc} > \\tau_{c+1}` (:math:`\\tau_{rice} = 0.25`,
   :math:`\\tau_{weed} = 0.15`); an anchor may survive for both classes.
3. keep the ``pre_nms_top_k`` (3,000; None: all) highest-scoring pairs: this bounds the cost of
   NMS, e.g. for an untrained model. torchvision's RetinaNet keeps 1,000 per FPN level, and our models
   have three levels. A cap of 1,000 over all levels cut the low-score tail of dense rice rows: AP50
   of the stage-2 model on ``synthetic:999:200`` was 0.726 with 1,000 and 0.743 with 2,000, 4,000 or
   no cap (docs/MODELS.md).
4. decode their boxes (:class:`BoxCoder`), clip to the image (``torchvision.ops.clip_boxes_to_image``)
   and drop boxes narrower or shorter than ``min_box_size`` px,
5. class-wise NMS at IoU 0.45 (``torchvision.ops.batched_nms``), then the ``max_detections`` best.

Returns {"boxes": [D, 4] xyxy input px, "scores": [D], "labels": [D] int64, "num_candidates": int}
per image, sorted by score; ``num_candidates`` counts the pairs of step 2, before the cap of step 3, so
a caller can tell whether the cap dropped any.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor
from torchvision.ops import batched_nms, clip_boxes_to_image, remove_small_boxes

from agrinav.perception.thresholds import NMS_IOU as DEFAULT_NMS_IOU  # the spec's 0.45
from agrinav.perception.thresholds import SCORE_THRESHOLDS as DEFAULT_SCORE_THRESHOLDS  # rice 0.25, weed 0.15

from .box_coder import BoxCoder

log = logging.getLogger("agrinav.perception.models.postprocess")

DEFAULT_PRE_NMS_TOP_K = 3000


def _thresholds(score_thresholds: dict | float | None, num_classes: int, device) -> Tensor:
    if score_thresholds is None:
        score_thresholds = DEFAULT_SCORE_THRESHOLDS
    if isinstance(score_thresholds, (int, float)):
        return torch.full((num_classes,), float(score_thresholds), device=device)
    out = torch.full((num_classes,), 0.05, device=device)
    for label, tau in score_thresholds.items():
        label = int(label)
        if not 1 <= label <= num_classes:
            raise ValueError(f"score threshold for label {label}, but labels are 1..{num_classes}")
        out[label - 1] = float(tau)
    missing = set(range(1, num_classes + 1)) - {int(k) for k in score_thresholds}
    if missing:
        log.debug("no score threshold for labels %s, using 0.05", sorted(missing))
    return out


def postprocess_detections(cls_logits: Tensor, bbox_regression: Tensor, anchors: Tensor,
                           image_size: tuple[int, int], box_coder: BoxCoder,
                           score_thresholds: dict | float | None = None, nms_iou: float = DEFAULT_NMS_IOU,
                           max_detections: int = 100, pre_nms_top_k: int | None = DEFAULT_PRE_NMS_TOP_K,
                           min_box_size: float = 1e-2) -> list[dict]:
    """Detections per image from raw head outputs ``cls_logits`` [B, N, C], ``bbox_regression`` [B, N, 4].

    ``anchors`` [N, 4] in input pixels, ``image_size`` (H, W) of the network input; ``pre_nms_top_k``
    None keeps every pair at or above its threshold (what the spraying path's rice veto needs).
    """
    B, N, C = cls_logits.shape
    taus = _thresholds(score_thresholds, C, cls_logits.device)
    results = []
    for b in range(B):
        scores = torch.sigmoid(cls_logits[b].detach())
        keep = scores >= taus[None, :]  # at or above: a rice box exactly at its threshold still vetoes
        idx = torch.nonzero(keep, as_tuple=False)  # [M, 2] (anchor, column)
        s = scores[idx[:, 0], idx[:, 1]]
        num_candidates = int(s.numel())
        if pre_nms_top_k is not None and s.numel() > pre_nms_top_k:
            s, order = s.topk(pre_nms_top_k)
            idx = idx[order]
        a_idx, cols = idx[:, 0], idx[:, 1]
        boxes = box_coder.decode(bbox_regression[b].detach()[a_idx], anchors[a_idx].to(bbox_regression))
        boxes = clip_boxes_to_image(boxes, (int(image_size[0]), int(image_size[1])))
        if min_box_size > 0 and boxes.numel():
            ok = remove_small_boxes(boxes, min_box_size)
            boxes, s, cols = boxes[ok], s[ok], cols[ok]
        kept = batched_nms(boxes, s, cols, nms_iou)[:max_detections]
        results.append({"boxes": boxes[kept], "scores": s[kept], "labels": (cols[kept] + 1).to(torch.int64),
                        "num_candidates": num_candidates})
    return results
