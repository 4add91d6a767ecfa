"""Dense detection heads shared across pyramid levels (RetinaNet layout).

A head has a classification tower and a regression tower (same structure, separate weights), each
followed by a 3x3 output conv: :math:`A \\cdot C` logits and :math:`A \\cdot 4` deltas per cell.
Outputs are flattened to [B, sum_l H_l W_l A, K] in level -> y -> x -> anchor order (the anchor
generator's order). The classification bias starts at :math:`-\\log((1-\\pi)/\\pi)`, :math:`\\pi = 0.01`
(Lin et al. 2017), so the initial loss is not swamped by the background.

Towers:

* :func:`retina_tower` - ``n_convs`` 3x3 convs at ``channels`` (+norm, ReLU); dense or
  depthwise-separable (the lightweight heads); optionally followed by ``residual_blocks``
  inverted-residual blocks that start as identities (:class:`~.layers.InvertedResidual`).
* :func:`eretina_tower` - WeedDet's ERetinaHead branch: 1x1 conv 256->64, then a Large Separable
  Convolution, a (k x 1) conv 64->64 then a (1 x k) conv 64->64 (k = 7), each + norm + ReLU.

With ``level_norms`` = the number of pyramid levels, every BatchNorm of the towers keeps one copy per
level (:class:`~.layers.LevelBatchNorm`): the convs stay shared, the statistics do not.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .layers import ConvNormAct, InvertedResidual, SeparableConv, split_batch_norms


def retina_tower(in_channels: int, channels: int, n_convs: int, norm: str = "gn", separable: bool = False,
                 residual_blocks: int = 0, expansion: int = 4) -> nn.Sequential:
    layers = []
    c = in_channels
    for _ in range(n_convs):
        layers.append(SeparableConv(c, channels, 3, 1, norm=norm) if separable else
                      ConvNormAct(c, channels, 3, 1, norm=norm))
        c = channels
    layers.extend(InvertedResidual(c, expansion, norm) for _ in range(residual_blocks))
    return nn.Sequential(*layers)


def eretina_tower(in_channels: int = 256, mid_channels: int = 64, kernel: int = 7, norm: str = "gn") -> nn.Sequential:
    return nn.Sequential(
        ConvNormAct(in_channels, mid_channels, 1, norm=norm),
        ConvNormAct(mid_channels, mid_channels, (kernel, 1), norm=norm),
        ConvNormAct(mid_channels, mid_channels, (1, kernel), norm=norm),
    )


def _flatten(x: Tensor, k: int) -> Tensor:
    n, _, h, w = x.shape
    return x.view(n, -1, k, h, w).permute(0, 3, 4, 1, 2).reshape(n, -1, k)


class DenseHead(nn.Module):
    """Classification + regression towers and output convs, applied to every pyramid level."""

    def __init__(self, cls_tower: nn.Module, reg_tower: nn.Module, tower_channels: int, num_anchors: int,
                 num_classes: int, prior: float = 0.01, out_kernel: int = 3, level_norms: int = 0):
        super().__init__()
        self.num_anchors = num_anchors
        self.num_classes = num_classes
        self.cls_tower = cls_tower
        self.reg_tower = reg_tower
        pad = out_kernel // 2
        self.cls_out = nn.Conv2d(tower_channels, num_anchors * num_classes, out_kernel, padding=pad)
        self.reg_out = nn.Conv2d(tower_channels, num_anchors * 4, out_kernel, padding=pad)
        for m in list(self.cls_tower.modules()) + list(self.reg_tower.modules()) + [self.cls_out, self.reg_out]:
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=0.01)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.constant_(self.cls_out.bias, -math.log((1 - prior) / prior))
        for m in self.modules():  # the loop above redrew their last convs: start them as identities again
            if isinstance(m, InvertedResidual):
                m.zero_last()
        # level_norms > 0: the towers' BatchNorms get one copy per pyramid level (convs stay shared)
        self.level_norms = level_norms
        self._level_bns = (split_batch_norms(self.cls_tower, level_norms) +
                           split_batch_norms(self.reg_tower, level_norms)) if level_norms else []

    def forward(self, feats: list[Tensor]) -> tuple[Tensor, Tensor]:
        if self.level_norms and len(feats) != self.level_norms:
            raise ValueError(f"the head has norms for {self.level_norms} pyramid levels, got {len(feats)}")
        cls, reg = [], []
        for i, f in enumerate(feats):
            for bn in self._level_bns:
                bn.level = i
            cls.append(_flatten(self.cls_out(self.cls_tower(f)), self.num_classes))
            reg.append(_flatten(self.reg_out(self.reg_tower(f)), 4))
        return torch.cat(cls, dim=1), torch.cat(reg, dim=1)
