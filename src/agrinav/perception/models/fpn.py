"""Feature pyramid (Lin et al. 2017), three levels P3-P5 (no P6/P7: the WeedDet "eFPN").

.. math::
    L_i = \\mathrm{conv}_{1\\times1}(C_i), \\quad
    T_5 = L_5, \\quad T_i = L_i + \\mathrm{up}_{nearest}(T_{i+1}), \\quad
    P_i = \\mathrm{conv}_{3\\times3}(T_i)

Same structure as ``torchvision.ops.FeaturePyramidNetwork`` (which it matches parameter for
parameter in the dense case), plus a depthwise-separable option for the 3x3 output convs and the
option to leave them out (``output_convs=False``: :math:`P_i = T_i`).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .layers import ConvNormAct, SeparableConv


class FPN(nn.Module):
    """Top-down pyramid over backbone features ordered fine -> coarse."""

    def __init__(self, in_channels: list[int], out_channels: int = 256, output_convs: bool = True,
                 separable: bool = False, norm: str = "none"):
        super().__init__()
        self.out_channels = out_channels
        self.lateral = nn.ModuleList(ConvNormAct(c, out_channels, 1, norm=norm, act=False) for c in in_channels)
        if output_convs:
            make = (lambda: SeparableConv(out_channels, out_channels, 3, norm="bn" if norm == "none" else norm,
                                          act=False)) if separable else \
                   (lambda: ConvNormAct(out_channels, out_channels, 3, norm=norm, act=False))
            self.output = nn.ModuleList(make() for _ in in_channels)
        else:
            self.output = None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        lat = [l(f) for l, f in zip(self.lateral, feats)]
        outs = [lat[-1]]
        for i in range(len(lat) - 2, -1, -1):
            up = F.interpolate(outs[0], size=lat[i].shape[-2:], mode="nearest")
            outs.insert(0, lat[i] + up)
        if self.output is not None:
            outs = [o(t) for o, t in zip(self.output, outs)]
        return outs
