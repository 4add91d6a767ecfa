"""Anchor assignment: IoU thresholds (RetinaNet; :class:`Matcher`) or ATSS (:class:`AtssMatcher`).

Both return, for each anchor, the index of its ground-truth box, ``BELOW_LOW_THRESHOLD`` (-1,
background) or ``BETWEEN_THRESHOLDS`` (-2, ignored), through ``match(gt_boxes, anchors,
anchors_per_level)``; :func:`make_matcher` builds the one a :class:`MatcherParams` names.

**IoU thresholds** (``assigner="iou"``, the spec's and torchvision's ``Matcher`` semantics).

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

**ATSS** (``assigner="atss"``; Zhang et al., "Bridging the Gap Between Anchor-based and Anchor-free
Detection via Adaptive Training Sample Selection", CVPR 2020; as in the authors' code). For each
ground-truth box g:

1. on each pyramid level l, the candidates :math:`C_g^l` are the ``atss_topk`` x A anchors whose
   centres are nearest to g's centre (A anchors per location: the ``atss_topk`` nearest positions);
2. :math:`t_g = \\mu_g + \\sigma_g`, the mean plus the standard deviation of the IoUs between g and
   all its candidates :math:`C_g = \\bigcup_l C_g^l`;
3. a candidate n is positive for g if :math:`M_{gn} \\ge t_g` and its centre lies inside g;
4. an anchor positive for several boxes goes to the one it overlaps most; every other anchor is
   background (ATSS ignores none).

The threshold adapts to each box: a small plant whose best anchor IoU is 0.3 still gets the few
anchors that overlap it best, a large one only its well-overlapping anchors, with no IoU
hyper-parameter to tune.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.ops import box_iou

from agrinav.config import check

BELOW_LOW_THRESHOLD = -1
BETWEEN_THRESHOLDS = -2
ASSIGNERS = ("iou", "atss")


@dataclass
class MatcherParams:
    """Anchor-to-ground-truth assignment thresholds."""

    high_threshold: float = 0.5  # IoU; an anchor with best IoU >= this is positive
    low_threshold: float = 0.4  # IoU; an anchor with best IoU < this is negative; between is ignored
    allow_low_quality_matches: bool = True  # keep each box's best anchor(s) positive even below high_threshold
    low_quality_min_iou: float = 0.0  # IoU; a box's best anchor is kept only if its IoU is > this
    assigner: str = "iou"  # iou (thresholds above) | atss (adaptive; the thresholds are then unused)
    atss_topk: int = 9  # anchor positions per pyramid level taken as ATSS candidates of each box

    def validate(self) -> None:
        check(self.assigner in ASSIGNERS, "assigner", f"must be one of {ASSIGNERS}, got {self.assigner!r}")
        check(isinstance(self.atss_topk, int) and self.atss_topk >= 1, "atss_topk", "must be an int >= 1")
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

    def match(self, gt_boxes: Tensor, anchors: Tensor, anchors_per_level=None) -> Tensor:
        """Matches [N] of ground-truth boxes [G, 4] against anchors [N, 4] (levels play no part)."""
        return self(box_iou(gt_boxes.to(anchors.dtype), anchors))


class AtssMatcher:
    """ATSS assignment (module docstring): adaptive IoU threshold per box from its nearest anchors."""

    def __init__(self, params: MatcherParams | None = None, anchors_per_location: int = 1):
        self.params = params or MatcherParams(assigner="atss")
        self.params.validate()
        if anchors_per_location < 1:
            raise ValueError(f"anchors_per_location must be >= 1, got {anchors_per_location}")
        self.anchors_per_location = int(anchors_per_location)

    def match(self, gt_boxes: Tensor, anchors: Tensor, anchors_per_level=None) -> Tensor:
        """Matches [N] of ground-truth boxes [G, 4] against anchors [N, 4], the concatenation of the
        levels' anchors in ``anchors_per_level`` counts (None: one level)."""
        n = anchors.shape[0]
        out = torch.full((n,), BELOW_LOW_THRESHOLD, dtype=torch.int64, device=anchors.device)
        if gt_boxes.numel() == 0 or n == 0:
            return out
        gt = gt_boxes.to(anchors.dtype).reshape(-1, 4)
        counts = [n] if anchors_per_level is None else [int(c) for c in anchors_per_level]
        if sum(counts) != n:
            raise ValueError(f"anchors_per_level sums to {sum(counts)}, but there are {n} anchors")
        iou = box_iou(gt, anchors)  # [G, N]
        g_ctr = (gt[:, :2] + gt[:, 2:]) / 2.0
        a_ctr = (anchors[:, :2] + anchors[:, 2:]) / 2.0
        dist = torch.cdist(g_ctr, a_ctr)  # [G, N]
        cands, start = [], 0
        for c in counts:
            if c:
                k = min(self.params.atss_topk * self.anchors_per_location, c)
                cands.append(dist[:, start:start + c].topk(k, dim=1, largest=False).indices + start)
            start += c
        cand = torch.cat(cands, dim=1)  # [G, K]
        cand_iou = iou.gather(1, cand)
        # torch.std is unbiased, as in the authors' code; a single candidate has no spread
        spread = cand_iou.std(dim=1) if cand_iou.shape[1] > 1 else torch.zeros_like(cand_iou[:, 0])
        thresh = cand_iou.mean(dim=1) + spread  # [G]
        c_ctr = a_ctr[cand]  # [G, K, 2]
        inside = torch.stack([c_ctr[..., 0] - gt[:, None, 0], c_ctr[..., 1] - gt[:, None, 1],
                              gt[:, None, 2] - c_ctr[..., 0], gt[:, None, 3] - c_ctr[..., 1]],
                             dim=-1).min(dim=-1).values > 0.01
        pos = (cand_iou >= thresh[:, None]) & inside  # [G, K]
        masked = torch.full_like(iou, -1.0)
        g_idx = torch.arange(gt.shape[0], device=anchors.device)[:, None].expand_as(cand)
        masked[g_idx[pos], cand[pos]] = iou[g_idx[pos], cand[pos]]
        best, which = masked.max(dim=0)
        hit = best >= 0
        out[hit] = which[hit]
        return out


def make_matcher(params: MatcherParams | None = None, anchors_per_location: int = 1):
    """The matcher ``params.assigner`` names: :class:`Matcher` (iou) or :class:`AtssMatcher` (atss)."""
    params = params or MatcherParams()
    params.validate()
    if params.assigner == "atss":
        return AtssMatcher(params, anchors_per_location)
    return Matcher(params)


def match_anchors(gt_boxes: Tensor, anchors: Tensor, matcher, anchors_per_level=None) -> Tensor:
    """Matches [N] for one image's ground-truth boxes [G, 4] against anchors [N, 4] (per-level counts
    ``anchors_per_level`` for ATSS; the IoU matcher ignores them)."""
    if gt_boxes.numel() == 0:
        return torch.full((anchors.shape[0],), BELOW_LOW_THRESHOLD, dtype=torch.int64, device=anchors.device)
    return matcher.match(gt_boxes, anchors, anchors_per_level)
