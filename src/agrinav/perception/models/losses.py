"""Losses for the dense detectors: VariFocal, focal, class-weighted BCE, SmoothL1 and GIoU.

All classification losses act element-wise on logits :math:`x` [N, C] (one sigmoid per class
column; column c is label c+1, so column 0 = rice, column 1 = weed) with :math:`p = \\sigma(x)`.

**VariFocal loss** (Zhang et al., VarifocalNet, CVPR 2021, eq. 2; the published form, as in
mmdetection's ``varifocal_loss`` with ``iou_weighted=True``): with IoU-aware target :math:`q`,

.. math::
    \\mathrm{VFL}(p, q) = \\begin{cases} -q\\,[q \\log p + (1-q) \\log(1-p)] & q > 0 \\\\
                                     -\\alpha\\, p^{\\gamma} \\log(1-p) & q = 0 \\end{cases}

:math:`\\alpha = 0.75,\\ \\gamma = 2`. For a positive anchor, :math:`q` is the IoU between its
*decoded predicted box* and its assigned ground-truth box (detached) in the ground-truth class
column and 0 in the other columns; negatives have :math:`q = 0` everywhere; ignored anchors are
left out. Positives are weighted by :math:`q` itself and are *not* down-weighted by a focal term.

**Focal loss** (Lin et al. 2017): ``torchvision.ops.sigmoid_focal_loss``,
:math:`-\\alpha_t (1-p_t)^\\gamma \\log p_t`.

**Class-weighted BCE** (spec, lightweight model):
:math:`L_{cls} = -\\sum_i w_{c_i} [y_i \\log \\hat y_i + (1-y_i) \\log(1-\\hat y_i)]` where i runs over
(anchor, class-column) elements and :math:`w_{c}` is the weight of column c (rice 1, weed 3).

**SmoothL1** on encoded deltas :math:`d = t_{pred} - t_{gt}`:
:math:`0.5 d^2/\\beta` if :math:`|d| < \\beta`, else :math:`|d| - 0.5\\beta` (spec: :math:`\\beta = 1`).

**GIoU loss** on decoded boxes: :math:`1 - \\mathrm{GIoU}`,
:math:`\\mathrm{GIoU} = \\mathrm{IoU} - |u \\setminus (\\tilde x \\cup x)| / |u|`
(``torchvision.ops.generalized_box_iou_loss``).

**Cross-class term** (``cross_class_weight`` > 0; ours, off by default): on every anchor near a box
of one class (IoU >= the matcher's low threshold with it, or positive for it) and near no box of
class c, the score of class c is pushed to 0 by plain BCE, without a focal factor:

.. math:: L_{cross} = \\sum_{(a, c) \\in X} -\\log(1 - p_{a,c}) = \\sum_{(a, c) \\in X} \\mathrm{softplus}(x_{a,c})

Focal loss spends almost nothing on a negative scoring 0.05-0.3 (its factor :math:`p^\\gamma` is
0.0025-0.09), so a weed plant keeps a low rice score beside its weed score, a "rice twin", which the
sprayer's rice veto (docs/SPRAYING.md) must read as rice. All boxes count for "near", difficult ones
too (a hidden weed is still no rice plant).

Every term is summed over elements and divided by the number of positive anchors in the batch
(at least 1), the RetinaNet / VFNet normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import box_iou, generalized_box_iou_loss, sigmoid_focal_loss

from agrinav.config import check

from .box_coder import BoxCoder
from .matcher import BELOW_LOW_THRESHOLD, BETWEEN_THRESHOLDS, Matcher, match_anchors

CLS_LOSSES = ("vfl", "focal", "bce")


@dataclass
class DenseLossParams:
    """Loss of a dense anchor-based detector."""

    cls_loss: str = "vfl"  # one of vfl | focal | bce; classification loss
    class_weights: tuple[float, ...] = (1.0, 1.0)  # 1; weight per class column (rice, weed)
    vfl_alpha: float = 0.75  # 1; VariFocal negative weight alpha
    vfl_gamma: float = 2.0  # 1; VariFocal negative exponent gamma
    focal_alpha: float = 0.25  # 1; focal-loss alpha (torchvision default)
    focal_gamma: float = 2.0  # 1; focal-loss gamma
    smooth_l1_beta: float = 1.0  # delta units; SmoothL1 quadratic/linear switch (spec: 1)
    cls_weight: float = 1.0  # 1; weight of the classification term
    smooth_l1_weight: float = 1.0  # 1; weight of the SmoothL1 term (the spec's lambda)
    giou_weight: float = 1.0  # 1; weight of the GIoU term (0 disables it)
    cross_class_weight: float = 0.0  # 1; weight of the cross-class term (other classes' scores near a box; 0 off)

    def validate(self) -> None:
        check(self.cls_loss in CLS_LOSSES, "cls_loss", f"must be one of {', '.join(CLS_LOSSES)}")
        check(len(self.class_weights) > 0 and all(w >= 0 for w in self.class_weights), "class_weights",
              "need non-negative weights")
        check(0.0 <= self.vfl_alpha, "vfl_alpha", "must be >= 0")
        check(self.vfl_gamma >= 0, "vfl_gamma", "must be >= 0")
        check(0.0 <= self.focal_alpha <= 1.0 or self.focal_alpha < 0, "focal_alpha", "must be in [0, 1] (or < 0 off)")
        check(self.focal_gamma >= 0, "focal_gamma", "must be >= 0")
        check(self.smooth_l1_beta > 0, "smooth_l1_beta", "must be > 0")
        for k in ("cls_weight", "smooth_l1_weight", "giou_weight", "cross_class_weight"):
            check(getattr(self, k) >= 0, k, "must be >= 0")


def varifocal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.75, gamma: float = 2.0,
                   reduction: str = "none") -> Tensor:
    """VariFocal loss of ``logits`` against IoU-aware targets ``targets`` (same shape, in [0, 1])."""
    p = torch.sigmoid(logits)
    targets = targets.to(logits.dtype)
    pos = targets > 0
    # positives: weight q (no focal down-weighting); negatives: alpha * p^gamma (gradient flows through p)
    weight = torch.where(pos, targets, alpha * p.pow(gamma))
    loss = F.binary_cross_entropy_with_logits(logits, targets, reduction="none") * weight
    return _reduce(loss, reduction)


def weighted_bce_loss(logits: Tensor, targets: Tensor, class_weights: Tensor | None = None,
                      reduction: str = "none") -> Tensor:
    """Binary cross-entropy with a weight per class column (last dimension)."""
    loss = F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), reduction="none")
    if class_weights is not None:
        loss = loss * class_weights.to(loss)
    return _reduce(loss, reduction)


def focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0,
               reduction: str = "none") -> Tensor:
    """``torchvision.ops.sigmoid_focal_loss`` (binary targets)."""
    return sigmoid_focal_loss(logits, targets.to(logits.dtype), alpha=alpha, gamma=gamma, reduction=reduction)


def giou_loss(pred: Tensor, target: Tensor, reduction: str = "none") -> Tensor:
    """1 - GIoU of paired xyxy boxes (``torchvision.ops.generalized_box_iou_loss``)."""
    return generalized_box_iou_loss(pred, target, reduction=reduction)


def elementwise_box_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of paired boxes a[i], b[i] (xyxy) -> [N]; the diagonal of ``torchvision.ops.box_iou``."""
    lt = torch.maximum(a[:, :2], b[:, :2])
    rb = torch.minimum(a[:, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    return inter / (area_a + area_b - inter).clamp(min=1e-9)


def _reduce(loss: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    raise ValueError(f"unknown reduction {reduction!r}")


def classification_loss(logits: Tensor, targets: Tensor, params: DenseLossParams) -> Tensor:
    """Summed classification loss of the chosen kind with per-column class weights.

    ``targets`` holds q (IoU) for VFL and 0/1 for focal and BCE.
    """
    w = torch.as_tensor(params.class_weights, dtype=logits.dtype, device=logits.device)
    if w.numel() != logits.shape[-1]:
        raise ValueError(f"class_weights has {w.numel()} entries for {logits.shape[-1]} class columns")
    if params.cls_loss == "vfl":
        loss = varifocal_loss(logits, targets, params.vfl_alpha, params.vfl_gamma)
    elif params.cls_loss == "focal":
        loss = focal_loss(logits, targets, params.focal_alpha, params.focal_gamma)
    else:
        loss = weighted_bce_loss(logits, targets)
    return (loss * w).sum()


def cross_class_mask(boxes: Tensor, labels: Tensor, anchors: Tensor, num_classes: int, near_iou: float,
                     pos: Tensor | None = None, pos_cols: Tensor | None = None) -> Tensor:
    """[N, C] bool: the (anchor, class column) pairs of the cross-class term.

    Anchor a is *near* a box when their IoU is >= ``near_iou`` or a is a positive assigned to it (``pos``,
    with the assigned boxes' columns ``pos_cols``; the low-quality rule may make a positive below
    ``near_iou``). Pair (a, c) is in the mask when a is near a box of another class and near no box of
    class c: a rice column beside a rice plant is left to the classification loss.
    """
    n = anchors.shape[0]
    near = torch.zeros((n, num_classes), dtype=torch.bool, device=anchors.device)
    if labels.numel():
        close = box_iou(boxes, anchors) >= near_iou  # [G, N]
        for c in range(num_classes):
            of_c = labels == c + 1
            if of_c.any():
                near[:, c] = close[of_c].any(0)
    if pos is not None and pos.numel():
        near[pos, pos_cols] = True
    near_other = torch.zeros_like(near)  # [a, c]: near a box of a class other than c
    for c in range(num_classes):
        near_other[:, c] = torch.cat([near[:, :c], near[:, c + 1:]], 1).any(1)
    return near_other & ~near


def cross_class_loss(logits: Tensor, boxes: Tensor, labels: Tensor, anchors: Tensor, near_iou: float,
                     pos: Tensor | None = None, pos_cols: Tensor | None = None) -> Tensor:
    """Summed :math:`\\mathrm{softplus}(x_{a,c})` (BCE towards 0) over :func:`cross_class_mask`'s pairs."""
    mask = cross_class_mask(boxes, labels, anchors, logits.shape[-1], near_iou, pos, pos_cols)
    return F.softplus(logits[mask]).sum()


def dense_detection_loss(outputs: dict, targets: list[dict], box_coder: BoxCoder, matcher: Matcher,
                         params: DenseLossParams) -> dict[str, Tensor]:
    """Total loss of a dense detector's raw outputs against ground truth.

    ``outputs``: "cls_logits" [B, N, C], "bbox_regression" [B, N, 4], "anchors" [N, 4] (input px),
    optionally "anchors_per_level" (counts, for an ATSS matcher).
    ``targets``: per image {"boxes": [G, 4] xyxy input px, "labels": [G] in 1..C, optionally "difficult": [G]
    bool}. A difficult box gets no positive anchor; the anchors the matcher would not make background
    for it (with the IoU matcher: IoU >= its low threshold, and its best-overlapping anchor(s), the
    positive the low-quality rule would give it; with ATSS: its positives) are ignored instead of
    background, unless another box makes them positive.
    Returns {"loss", "cls", "smooth_l1", "giou", "cross_class", "num_pos"} (all but "loss" detached, for
    logging).

    .. math:: L = (w_{cls} L_{cls} + w_{l1} L_{SmoothL1} + w_{giou} L_{GIoU} + w_{x} L_{cross}) / \\max(1, N_{pos})
    """
    cls_logits = outputs["cls_logits"]
    reg = outputs["bbox_regression"]
    anchors = outputs["anchors"].to(reg)
    per_level = outputs.get("anchors_per_level")
    num_classes = cls_logits.shape[-1]
    cls_total = cls_logits.new_zeros(())
    l1_total = reg.new_zeros(())
    giou_total = reg.new_zeros(())
    cross_total = cls_logits.new_zeros(())
    num_pos = 0
    for b, tgt in enumerate(targets):
        boxes = torch.as_tensor(tgt["boxes"], dtype=reg.dtype, device=reg.device).reshape(-1, 4)
        labels = torch.as_tensor(tgt["labels"], dtype=torch.int64, device=reg.device).reshape(-1)
        if labels.numel() and (labels.min() < 1 or labels.max() > num_classes):
            raise ValueError(f"labels must be in 1..{num_classes}, got {labels.unique().tolist()}")
        all_boxes, all_labels = boxes, labels
        hard = tgt.get("difficult")
        hard = (torch.zeros_like(labels, dtype=torch.bool) if hard is None
                else torch.as_tensor(hard, dtype=torch.bool, device=reg.device).reshape(-1))
        if hard.any():  # difficult boxes: their anchors are ignored, neither positive nor background
            matches = match_anchors(boxes[~hard], anchors, matcher, per_level)
            near = match_anchors(boxes[hard], anchors, matcher, per_level) != BELOW_LOW_THRESHOLD
            matches[near & (matches < 0)] = BETWEEN_THRESHOLDS
            boxes, labels = boxes[~hard], labels[~hard]
        else:
            matches = match_anchors(boxes, anchors, matcher, per_level)
        pos = torch.nonzero(matches >= 0, as_tuple=False).squeeze(1)
        valid = matches != BETWEEN_THRESHOLDS
        num_pos += int(pos.numel())
        cls_target = torch.zeros_like(cls_logits[b])
        if pos.numel():
            gt = boxes[matches[pos]]
            cols = labels[matches[pos]] - 1
            deltas = reg[b, pos]
            target_deltas = box_coder.encode(gt, anchors[pos])
            l1_total = l1_total + F.smooth_l1_loss(deltas, target_deltas, beta=params.smooth_l1_beta,
                                                   reduction="sum")
            if params.giou_weight > 0 or params.cls_loss == "vfl":
                decoded = box_coder.decode(deltas, anchors[pos])
                if params.giou_weight > 0:
                    giou_total = giou_total + giou_loss(decoded, gt, reduction="sum")
            if params.cls_loss == "vfl":
                q = elementwise_box_iou(decoded.detach(), gt).clamp(min=0.0, max=1.0)
                cls_target[pos, cols] = q
            else:
                cls_target[pos, cols] = 1.0
        cls_total = cls_total + classification_loss(cls_logits[b][valid], cls_target[valid], params)
        if params.cross_class_weight > 0 and all_labels.numel():
            pos_cols = labels[matches[pos]] - 1 if pos.numel() else pos
            cross_total = cross_total + cross_class_loss(cls_logits[b], all_boxes, all_labels, anchors,
                                                         matcher.params.low_threshold, pos, pos_cols)
    norm = float(max(1, num_pos))
    cls_term = cls_total / norm
    l1_term = l1_total / norm
    giou_term = giou_total / norm
    cross_term = cross_total / norm
    total = params.cls_weight * cls_term + params.smooth_l1_weight * l1_term + params.giou_weight * giou_term
    if params.cross_class_weight > 0:
        total = total + params.cross_class_weight * cross_term
    # keep the graph connected to the regression output even without positives
    total = total + 0.0 * reg.sum()
    return {"loss": total, "cls": cls_term.detach(), "smooth_l1": l1_term.detach(), "giou": giou_term.detach(),
            "cross_class": cross_term.detach(), "num_pos": torch.tensor(float(num_pos))}
