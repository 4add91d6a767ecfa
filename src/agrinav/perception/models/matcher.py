"""IoU-threshold anchor assignment (RetinaNet), same semantics as torchvision's ``Matcher``.

For an IoU matrix :math:`M \\in [0,1]^{G \\times N}` (ground truth x anchors), each anchor n gets
:math:`g^* = \\arg\\max_g M_{gn}`, :math:`m = M_{g^* n}` and

* positive (returns :math:`g^*`) if :math:`m \\ge` ``high`` (0.5),
* negative (returns ``BELOW_LOW_THRESHOLD`` = -1) if :math:`m <` ``low`` (0.4),
* ignored  (returns ``BETWEEN_THRESHOLDS`` = -2) otherwise.

With ``allow_low_quality_matches`` every ground-truth box g also keeps, as positives, the anchors
whose IoU equals g's best IoU :math:`\\max_n M_{gn}` (ties included, as torchvision), provided that
best IoU is above ``low_quality_min_iou`` (strictly; default 0, so a box that overlaps no anchor at
all does not turn every anchor positive). This gives every box at least one positive anchor, which
matters for small weeds that no anchor covers at IoU 0.5 (see docs/MODELS.md, anchor coverage).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.ops import box_iou

from agrinav.config import check

BELOW_LOW_THRESHOLD = -1
BETWEEN_THRESHOLDS = -2


@dataclass
class MatcherParams:
    """Anchor-to-ground-truth assignment thresholds."""

    high_threshold: float = 0.5  # IoU; an anchor with best IoU >= this is positive
    low_threshold: float = 0.4  # IoU; an anchor with best IoU < this is negative; between is ignored
    allow_low_quality_matches: bool = True  # keep each box's best anchor(s) positive even below high_threshold
    low_quality_min_iou: float = 0.0  # IoU; a box's best anchor is kept only if its IoU is > this

    def validate(self) -> None:
        check(0.0 < self.high_threshold <= 1.0, "high_threshold", "must be in (0, 1]")
        check(0.0 <= self.low_threshold <= self.high_threshold, "low_threshold", "must be in [0, high_threshold]")
        check(0.0 <= self.low_quality_min_iou < 1.0, "low_quality_min_iou", "must be in [0, 1)")


class Matcher:
    """Assign each anchor (column of an IoU matrix) a ground-truth index, -1 (negative) or -2 (ignored)."""

    def __init__(self, params: MatcherParams | None = None):
        self.params = params or MatcherParams()
        self.params.validate()

    def __call__(self, iou: Tensor) -> Tensor:
        """``iou`` [G, N] -> matches [N] int64."""
        n = iou.shape[1]
        if iou.numel() == 0 or iou.shape[0] == 0:
            return torch.full((n,), BELOW_LOW_THRESHOLD, dtype=torch.int64, device=iou.device)
        p = self.params
        vals, matches = iou.max(dim=0)
        all_matches = matches.clone()
        matches[vals < p.low_threshold] = BELOW_LOW_THRESHOLD
        matches[(vals >= p.low_threshold) & (vals < p.high_threshold)] = BETWEEN_THRESHOLDS
        if p.allow_low_quality_matches:
            best_per_gt = iou.max(dim=1).values  # [G]
            ok = best_per_gt > p.low_quality_min_iou
            hit = (iou == best_per_gt[:, None]) & ok[:, None]
            anchor_idx = torch.nonzero(hit.any(dim=0), as_tuple=False).squeeze(1)
            matches[anchor_idx] = all_matches[anchor_idx]
        return matches


def match_anchors(gt_boxes: Tensor, anchors: Tensor, matcher: Matcher) -> Tensor:
    """Matches [N] for one image's ground-truth boxes [G, 4] against anchors [N, 4]."""
    if gt_boxes.numel() == 0:
        return torch.full((anchors.shape[0],), BELOW_LOW_THRESHOLD, dtype=torch.int64, device=anchors.device)
    return matcher(box_iou(gt_boxes.to(anchors.dtype), anchors))
