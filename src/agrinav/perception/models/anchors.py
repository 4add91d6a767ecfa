"""Anchor generation for dense (RetinaNet-style) detectors, and anchor-coverage measurement.

An anchor of size :math:`s` and aspect ratio :math:`r = h/w` is the box of area :math:`s^2`

.. math::  w = s / \\sqrt{r}, \\qquad h = s \\sqrt{r}

centred at :math:`((x + o)\\,S, (y + o)\\,S)` for every cell :math:`(x, y)` of a pyramid level of
stride :math:`S` (pixels) and centre offset :math:`o` (0.5 = pixel-centre convention; torchvision
uses 0). Anchors are ordered level -> row y -> column x -> anchor a, with a = ratio_index * n_sizes
+ size_index (torchvision's order), which is also the order a head produces its outputs in after
``[B, A*K, H, W] -> [B, H, W, A, K] -> [B, H*W*A, K]``.

Per-level sizes come either explicitly (``sizes``) or from RetinaNet/mmdetection's octave rule

.. math::  s_{l,j} = \\text{base\\_scale} \\cdot S_l \\cdot 2^{j/3}, \\quad j = 0, 1, 2

(RetinaNet: base_scale 4, so 32 px at stride 8; WeedDet: base_scale 6, so 48 px at stride 8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor
from torchvision.ops import box_iou

from agrinav.config import check

OCTAVE_SCALES = (1.0, 2.0 ** (1.0 / 3.0), 2.0 ** (2.0 / 3.0))


@dataclass
class AnchorParams:
    """Anchor layout over the pyramid levels."""

    strides: tuple[int, ...] = (8, 16, 32)  # px; feature stride of each pyramid level (P3, P4, P5)
    sizes: tuple[tuple[float, ...], ...] | None = None  # px; explicit anchor sizes per level (overrides base_scale)
    base_scale: float = 4.0  # 1; anchor size = base_scale * stride * octave scale (RetinaNet 4, WeedDet 6)
    octave_scales: tuple[float, ...] = OCTAVE_SCALES  # 1; multipliers of base_scale * stride
    ratios: tuple[float, ...] = (0.5, 1.0, 2.0)  # 1; aspect ratios h/w
    center_offset: float = 0.5  # cells; anchor centre = (index + offset) * stride

    def validate(self) -> None:
        check(len(self.strides) > 0 and all(s > 0 for s in self.strides), "strides", "need positive strides")
        check(self.base_scale > 0, "base_scale", "must be > 0")
        check(len(self.octave_scales) > 0 and all(s > 0 for s in self.octave_scales), "octave_scales",
              "need positive scales")
        check(len(self.ratios) > 0 and all(r > 0 for r in self.ratios), "ratios", "need positive ratios")
        check(0.0 <= self.center_offset <= 1.0, "center_offset", "must be in [0, 1]")
        if self.sizes is not None:
            check(len(self.sizes) == len(self.strides), "sizes",
                  f"need one tuple of sizes per level ({len(self.strides)}), got {len(self.sizes)}")
            check(all(len(s) == len(self.sizes[0]) and len(s) > 0 for s in self.sizes), "sizes",
                  "every level needs the same, non-zero number of sizes")
            check(all(x > 0 for s in self.sizes for x in s), "sizes", "sizes must be > 0")

    def level_sizes(self) -> list[tuple[float, ...]]:
        """Anchor sizes (px) of each level."""
        if self.sizes is not None:
            return [tuple(float(x) for x in s) for s in self.sizes]
        return [tuple(self.base_scale * st * o for o in self.octave_scales) for st in self.strides]

    @property
    def num_anchors_per_location(self) -> int:
        return len(self.level_sizes()[0]) * len(self.ratios)


def normalize_sizes(sizes, n_levels: int) -> tuple[tuple[float, ...], ...] | None:
    """Accept ``None``, a flat list (same sizes at every level) or a list of per-level lists."""
    if sizes is None:
        return None
    sizes = list(sizes)
    if sizes and all(isinstance(s, (int, float)) for s in sizes):
        return tuple(tuple(float(s) for s in sizes) for _ in range(n_levels))
    return tuple(tuple(float(x) for x in s) for s in sizes)


def cell_anchors(sizes: Sequence[float], ratios: Sequence[float]) -> Tensor:
    """Anchors [len(ratios)*len(sizes), 4] (xyxy) centred on the origin; ratio-major order."""
    s = torch.as_tensor(sizes, dtype=torch.float32)
    r = torch.as_tensor(ratios, dtype=torch.float32)
    h_ratio = torch.sqrt(r)
    w_ratio = 1.0 / h_ratio
    ws = (w_ratio[:, None] * s[None, :]).reshape(-1)
    hs = (h_ratio[:, None] * s[None, :]).reshape(-1)
    return torch.stack([-ws, -hs, ws, hs], dim=1) / 2.0


class AnchorGenerator:
    """Grid anchors for a list of feature-map sizes (cached per sizes/device/dtype)."""

    def __init__(self, params: AnchorParams | None = None):
        self.params = params or AnchorParams()
        self.params.validate()
        self._cells = [cell_anchors(s, self.params.ratios) for s in self.params.level_sizes()]
        self._cache: dict = {}

    @property
    def num_anchors_per_location(self) -> int:
        return self.params.num_anchors_per_location

    def level_anchors(self, level: int, height: int, width: int) -> Tensor:
        """Anchors [height*width*A, 4] of one level, row-major over cells then anchor index."""
        stride = float(self.params.strides[level])
        off = self.params.center_offset
        ys = (torch.arange(height, dtype=torch.float32) + off) * stride
        xs = (torch.arange(width, dtype=torch.float32) + off) * stride
        cy, cx = torch.meshgrid(ys, xs, indexing="ij")
        shifts = torch.stack([cx, cy, cx, cy], dim=-1).reshape(-1, 1, 4)
        return (shifts + self._cells[level][None]).reshape(-1, 4)

    def __call__(self, feature_sizes: Sequence[tuple[int, int]], device=None, dtype=torch.float32) -> Tensor:
        """All anchors [N, 4] in input pixels for feature maps of the given (H, W) per level."""
        feature_sizes = tuple((int(h), int(w)) for h, w in feature_sizes)
        if len(feature_sizes) != len(self.params.strides):
            raise ValueError(f"expected {len(self.params.strides)} feature levels, got {len(feature_sizes)}")
        if torch.jit.is_tracing():  # ONNX export: build the anchors inside the trace (a cached tensor is no output)
            anchors = torch.cat([self.level_anchors(i, h, w) for i, (h, w) in enumerate(feature_sizes)])
            return anchors.to(device=device, dtype=dtype)
        key = (feature_sizes, str(device), dtype)
        if key not in self._cache:
            if len(self._cache) > 8:
                self._cache.clear()
            anchors = torch.cat([self.level_anchors(i, h, w) for i, (h, w) in enumerate(feature_sizes)])
            self._cache[key] = anchors.to(device=device, dtype=dtype)
        return self._cache[key].clone()  # callers may modify their copy

    def for_image_size(self, height: int, width: int) -> Tensor:
        """Anchors for an input image of (height, width), assuming ceil-divided feature sizes."""
        sizes = [(math.ceil(height / s), math.ceil(width / s)) for s in self.params.strides]
        return self(sizes)


def best_anchor_iou(gt_boxes: Tensor, anchors: Tensor) -> Tensor:
    """Best IoU over all anchors for each ground-truth box: [G]."""
    if gt_boxes.numel() == 0:
        return torch.zeros(0)
    return box_iou(gt_boxes.float(), anchors.float()).max(dim=1).values


def anchor_coverage(boxes: Sequence[Tensor], anchors: Tensor, labels: Sequence[Tensor] | None = None,
                    iou_threshold: float = 0.5) -> dict:
    """Fraction of ground-truth boxes whose best anchor IoU >= ``iou_threshold``.

    A box below the threshold can only become positive through the matcher's low-quality rule
    (one anchor per box), which is the mechanism behind the spec's 0 % weed AP at 192 px.
    Returns ``{"n": G, "covered": fraction, "median_best_iou": ..., "by_label": {label: fraction}}``.
    """
    best, labs = [], []
    for i, b in enumerate(boxes):
        b = torch.as_tensor(b, dtype=torch.float32).reshape(-1, 4)
        best.append(best_anchor_iou(b, anchors))
        if labels is not None:
            labs.append(torch.as_tensor(labels[i], dtype=torch.int64).reshape(-1))
    best_t = torch.cat(best) if best else torch.zeros(0)
    all_b = torch.cat([torch.as_tensor(b, dtype=torch.float32).reshape(-1, 4) for b in boxes]) if boxes else \
        torch.zeros(0, 4)
    miss = best_t < iou_threshold
    ar = (all_b[:, 3] - all_b[:, 1]).clamp(min=1e-6) / (all_b[:, 2] - all_b[:, 0]).clamp(min=1e-6)
    odd = (ar < 0.5) | (ar > 2.0)
    out = {
        "n": int(best_t.numel()),
        # of the boxes not covered: the fraction whose aspect ratio h/w lies outside [1/2, 2]
        "uncovered_outside_1to2": float(odd[miss].float().mean()) if bool(miss.any()) else float("nan"),
        "outside_1to2": float(odd.float().mean()) if best_t.numel() else float("nan"),
        "covered": float((best_t >= iou_threshold).float().mean()) if best_t.numel() else float("nan"),
        "median_best_iou": float(best_t.median()) if best_t.numel() else float("nan"),
    }
    if labels is not None:
        lab_t = torch.cat(labs) if labs else torch.zeros(0, dtype=torch.int64)
        out["by_label"] = {int(k): float((best_t[lab_t == k] >= iou_threshold).float().mean())
                           for k in torch.unique(lab_t).tolist()}
    return out


def params_from_kwargs(strides, sizes, base_scale, octave_scales, ratios, center_offset) -> AnchorParams:
    """Build AnchorParams from a detector's flat config fields."""
    p = AnchorParams(strides=tuple(int(s) for s in strides),
                     sizes=normalize_sizes(sizes, len(strides)),
                     base_scale=float(base_scale), octave_scales=tuple(float(o) for o in octave_scales),
                     ratios=tuple(float(r) for r in ratios), center_offset=float(center_offset))
    p.validate()
    return p


__all__ = ["AnchorParams", "AnchorGenerator", "cell_anchors", "normalize_sizes", "best_anchor_iou",
           "anchor_coverage", "params_from_kwargs", "OCTAVE_SCALES"]
