"""Lightweight CNN-FPN (spec section "Lightweight CNN-FPN") and its ~1.68 M-parameter variant.

``lightweight`` (spec layout): 5-stage 3x3 conv + BN + ReLU backbone (32/64/128/256/512 ch, each
stage stride 2; ``convs_per_stage`` 3x3 convs per stage, default 2), FPN on stages 3-5 at 256 ch
(1x1 laterals + top-down add + 3x3 output convs), a shared head with three 3x3 256-ch convs per
branch, anchors 28/56/112 px x ratios 0.5/1/2 at every level (9 per cell), assignment IoU >= 0.5 /
< 0.4, class-weighted BCE (rice 1, weed 3) + lambda 1.0 SmoothL1 on positives (no GIoU).
Its real size is far above the spec's "1.68 M" (docs/MODELS.md).

``lightweight_ds``: the closest layout to 1.68 M: the same stages, channels, pyramid levels,
anchors-per-cell and head depth, with every 3x3 conv but the first made depthwise-separable
(3x3 depthwise + 1x1 pointwise), FPN and head kept at 256 channels, and 2/2/3/4/2 convs in stages
1-5 (the extra depth at strides 8 and 16, where ResNet puts it too): 1,674,454 parameters.
Defaults to focal classification loss (weights rice 1, weed 3) + SmoothL1 + GIoU and to per-level
octave anchors, base_scale 3 (24/30/38 px at P3, 48/60/76 at P4, 96/121/152 at P5): of the layouts
measured, the one whose anchor coverage stays high across 192-512 px inputs (docs/MODELS.md).

``p2_level: true`` (either layout; default off) adds a pyramid level at stride 4 from backbone stage 2,
below P3-P5, read by the same shared head (anchors base_scale x 4 px: 12/15/19 px at base_scale 3),
for plants smaller than P3's anchors. It costs about 2x the inference time of the bundled layout
(the head runs on 4x P3's cells); its FPN keys leave the others in place, so a trained model grows
into it with ``model.init`` (docs/MODELS.md, "A finer pyramid level").

``head_level_norms: true`` (needs ``head_norm: bn``) gives every BatchNorm of the shared head one copy
per pyramid level, so that each level is evaluated with its own statistics, as it is trained; the
bundled model has it (docs/MODELS.md, "Per-level BatchNorm in the head").
"""

from __future__ import annotations

from dataclasses import dataclass

from agrinav.config import check

from .backbones import LightweightBackbone, stage_conv_counts
from .detector import DenseDetector, DenseDetectorParams, make_params
from .fpn import FPN
from .heads import DenseHead, retina_tower
from .layers import NORMS

SPEC_ANCHOR_SIZES = ((28.0, 56.0, 112.0),) * 3


@dataclass
class LightweightParams(DenseDetectorParams):
    """Lightweight CNN-FPN architecture (defaults: the spec's layout)."""

    input_size: object = 192  # px; nominal input (spec: 192 CPU / 512 GPU)
    anchor_sizes: object = SPEC_ANCHOR_SIZES  # px; spec: 28/56/112 at every level
    cls_loss: str = "bce"  # vfl | focal | bce (spec: class-weighted BCE)
    class_weights: tuple[float, ...] = (1.0, 3.0)  # 1; (rice, weed) classification weights (spec)
    giou_weight: float = 0.0  # 1; spec: SmoothL1 only
    channels: tuple[int, ...] = (32, 64, 128, 256, 512)  # channels of stages 1-5
    convs_per_stage: object = 2  # count; 3x3 convs per stage (first has stride 2): an int or 5 ints
    separable: bool = False  # depthwise-separable 3x3 convs (all but the first conv)
    fpn_channels: int = 256  # channels of P3-P5
    fpn_output_convs: bool = True  # 3x3 conv after each top-down sum
    head_channels: int = 256  # channels of the head towers
    head_convs: int = 3  # count; 3x3 convs per head branch
    head_norm: str = "gn"  # bn | gn | none; normalisation in the shared head
    head_separable: bool = False  # depthwise-separable head convs
    backbone_residual_blocks: object = 0  # count; BasicBlocks appended to each stage (an int or 5 ints; start as identities)
    head_residual_blocks: int = 0  # count; inverted-residual blocks after each branch's convs (start as identities)
    head_residual_expansion: int = 4  # 1; their inner width, in multiples of the branch's channels
    head_level_norms: bool = False  # one BatchNorm per pyramid level in the shared head (head_norm bn)
    p2_level: bool = False  # add a P2 level (stride 4, from stage 2) below P3-P5, for plants under ~16 px

    def validate(self) -> None:
        super().validate()
        check(len(self.channels) == 5 and all(c > 0 for c in self.channels), "channels", "need 5 positive widths")
        try:
            stage_conv_counts(self.convs_per_stage)
        except ValueError as e:
            check(False, "convs_per_stage", str(e))
        try:
            stage_conv_counts(self.backbone_residual_blocks, "backbone_residual_blocks", minimum=0)
        except ValueError as e:
            check(False, "backbone_residual_blocks", str(e))
        check(self.fpn_channels > 0, "fpn_channels", "must be > 0")
        check(self.head_channels > 0, "head_channels", "must be > 0")
        check(self.head_convs >= 0, "head_convs", "must be >= 0")
        check(self.head_norm in NORMS, "head_norm", f"must be one of {NORMS}")
        check(self.head_residual_blocks >= 0, "head_residual_blocks", "must be >= 0")
        check(self.head_residual_expansion >= 1, "head_residual_expansion", "must be >= 1")
        check(not self.head_level_norms or self.head_norm == "bn", "head_level_norms", "needs head_norm: bn")


LIGHTWEIGHT_DEFAULTS: dict = {}

LIGHTWEIGHT_DS_DEFAULTS: dict = {
    "input_size": 256,
    "separable": True,
    "convs_per_stage": (2, 2, 3, 4, 2),
    "head_separable": True,
    "anchor_sizes": None,
    "anchor_base_scale": 3.0,
    "cls_loss": "focal",
    "giou_weight": 1.0,
}


def build_lightweight(name: str = "lightweight", **kwargs) -> DenseDetector:
    defaults = LIGHTWEIGHT_DS_DEFAULTS if name == "lightweight_ds" else LIGHTWEIGHT_DEFAULTS
    p = make_params(LightweightParams, defaults, kwargs)
    backbone = LightweightBackbone(p.channels, p.convs_per_stage, p.separable,
                                   residual_blocks=p.backbone_residual_blocks, from_stage=2 if p.p2_level else 3)
    fine = 1 if p.p2_level else 0
    fpn = FPN(list(backbone.out_channels[fine:]), p.fpn_channels, output_convs=p.fpn_output_convs,
              separable=p.separable, fine_in_channels=tuple(backbone.out_channels[:fine]))
    A = p.anchor_params(backbone.strides).num_anchors_per_location
    c = p.head_channels if p.head_convs > 0 else p.fpn_channels
    def tower():
        return retina_tower(p.fpn_channels, p.head_channels, p.head_convs, p.head_norm, p.head_separable,
                            p.head_residual_blocks, p.head_residual_expansion)

    head = DenseHead(tower(), tower(), c, A, p.num_classes,
                     level_norms=len(backbone.strides) if p.head_level_norms else 0)
    return DenseDetector(name, p, backbone, fpn, head, backbone.strides)
