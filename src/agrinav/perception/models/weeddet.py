"""WeedDet (Peng et al. 2022): Det-ResNet-50 + eFPN (P3-P5, 256 ch) + ERetinaHead; VFL + SmoothL1 + GIoU.

Layers (see docs/MODELS.md for the parameter table):

* backbone :class:`~.backbones.DetResNet50` -> C3/C4/C5 (512/1024/2048 ch, strides 8/16/32);
* eFPN :class:`~.fpn.FPN` -> P3/P4/P5, 256 ch (1x1 laterals, nearest top-down add, 3x3 outputs);
* ERetinaHead (shared over levels) per branch: 1x1 256->64, (7x1) 64->64, (1x7) 64->64, each +GN+ReLU,
  then a 3x3 output conv 64 -> 9*2 logits / 9*4 deltas;
* anchors: 9 per cell, ratios h/w {1:2, 1:1, 2:1}, octaves {2^0, 2^(1/3), 2^(2/3)}, size =
  base_scale 6 x stride x octave (mmdetection's ``octave_base_scale``; RetinaNet uses 4): P3 48-76 px,
  P4 96-152 px, P5 192-305 px;
* assignment IoU >= 0.5 positive, < 0.4 negative, between ignored, plus low-quality matches.
"""

from __future__ import annotations

from dataclasses import dataclass

from agrinav.config import check

from .backbones import DetResNet50
from .detector import DenseDetector, DenseDetectorParams, make_params
from .fpn import FPN
from .heads import DenseHead, eretina_tower
from .layers import NORMS


@dataclass
class WeedDetParams(DenseDetectorParams):
    """WeedDet architecture (defaults: the spec)."""

    input_size: object = 512  # px; nominal input (spec trained at 600x1000; any size works)
    anchor_base_scale: float = 6.0  # 1; WeedDet's base anchor scale: size = 6 * stride * octave
    cls_loss: str = "vfl"  # vfl | focal | bce (spec: VariFocal)
    giou_weight: float = 1.0  # 1; GIoU term weight (spec: sum of the three terms)
    backbone_norm: str = "bn"  # bn | gn | none; normalisation in Det-ResNet-50
    fpn_channels: int = 256  # channels of P3-P5
    head_channels: int = 64  # channels after the head's 1x1 reduction
    lsc_kernel: int = 7  # k of the Large Separable Convolution (k x 1 then 1 x k)
    head_norm: str = "gn"  # bn | gn | none; normalisation in the shared head (GN: works at batch size 2)

    def validate(self) -> None:
        super().validate()
        check(self.backbone_norm in NORMS, "backbone_norm", f"must be one of {NORMS}")
        check(self.head_norm in NORMS, "head_norm", f"must be one of {NORMS}")
        check(self.fpn_channels > 0, "fpn_channels", "must be > 0")
        check(self.head_channels > 0, "head_channels", "must be > 0")
        check(self.lsc_kernel >= 1 and self.lsc_kernel % 2 == 1, "lsc_kernel", "must be an odd kernel size")


def build_weeddet(**kwargs) -> DenseDetector:
    p = make_params(WeedDetParams, {}, kwargs)
    backbone = DetResNet50(norm=p.backbone_norm)
    fpn = FPN(list(backbone.out_channels), p.fpn_channels, output_convs=True)
    A = p.anchor_params().num_anchors_per_location
    head = DenseHead(eretina_tower(p.fpn_channels, p.head_channels, p.lsc_kernel, p.head_norm),
                     eretina_tower(p.fpn_channels, p.head_channels, p.lsc_kernel, p.head_norm),
                     p.head_channels, A, p.num_classes)
    return DenseDetector("weeddet", p, backbone, fpn, head, backbone.strides)
