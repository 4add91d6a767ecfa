"""Feature pyramid (Lin et al. 2017), levels P3-P5 (no P6/P7: the WeedDet "eFPN"), optionally a finer P2.

.. math::
    L_i = \\mathrm{conv}_{1\\times1}(C_i), \\quad
    T_5 = L_5, \\quad T_i = L_i + \\mathrm{up}_{nearest}(T_{i+1}), \\quad
    P_i = \\mathrm{conv}_{3\\times3}(T_i)

Same structure as ``torchvision.ops.FeaturePyramidNetwork`` (which it matches parameter for
parameter in the dense case), plus a depthwise-separable option for the 3x3 output convs and the
option to leave them out (``output_convs=False``: :math:`P_i = T_i`).

``fine_in_channels`` adds pyramid levels finer than the first of ``in_channels`` (e.g. P2 at stride 4
from the stride-4 backbone stage), built by the same rule (:math:`T_2 = L_2 + \\mathrm{up}(T_3)`). Their
modules live in ``fine_lateral`` / ``fine_output`` so that the keys of the other levels do not move:
a trained three-level pyramid loads into the grown one and only the new level's weights are missing
(docs/MODELS.md, "A finer pyramid level"). Their 3x3 output convs are always depthwise-separable: a
level has 4x the cells of the next coarser one. ``forward`` takes the finer features first, fine -> coarse.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .layers import ConvNormAct, SeparableConv


class FPN(nn.Module):
    """Top-down pyramid over backbone features ordered fine -> coarse."""

    def __init__(self, in_channels: list[int], out_channels: int = 256, output_convs: bool = True,
                 separable: bool = False, norm: str = "none", fine_in_channels: tuple[int, ...] = ()):
        super().__init__()
        self.out_channels = out_channels
        def lateral(c):
            return ConvNormAct(c, out_channels, 1, norm=norm, act=False)
        self.lateral = nn.ModuleList(lateral(c) for c in in_channels)
        self.fine_lateral = nn.ModuleList(lateral(c) for c in fine_in_channels) if fine_in_channels else None
        if output_convs:
            def separable_conv():
                return SeparableConv(out_channels, out_channels, 3, norm="bn" if norm == "none" else norm, act=False)

            def make():
                return separable_conv() if separable else ConvNormAct(out_channels, out_channels, 3, norm=norm,
                                                                      act=False)
            self.output = nn.ModuleList(make() for _ in in_channels)
            # a finer level has 4x the cells of the next: its output conv is always depthwise-separable
            self.fine_output = nn.ModuleList(separable_conv() for _ in fine_in_channels) if fine_in_channels else None
        else:
            self.output = self.fine_output = None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        laterals = list(self.fine_lateral or []) + list(self.lateral)
        if len(laterals) != len(feats):
            raise ValueError(f"the pyramid takes {len(laterals)} feature maps, got {len(feats)}")
        lat = [l(f) for l, f in zip(laterals, feats)]
        outs = [lat[-1]]
        for i in range(len(lat) - 2, -1, -1):
            up = F.interpolate(outs[0], size=lat[i].shape[-2:], mode="nearest")
            outs.insert(0, lat[i] + up)
        if self.output is not None:
            outs = [o(t) for o, t in zip(list(self.fine_output or []) + list(self.output), outs)]
        return outs
