"""The detector interface (docs/MODELS.md, DETECTION contract) and the dense anchor-based detector.

``DenseDetector`` = backbone -> FPN -> shared head, plus an :class:`AnchorGenerator`, a
:class:`BoxCoder`, a matcher (IoU thresholds or ATSS, ``assigner``) and :class:`DenseLossParams`;
WeedDet and the lightweight models are instances of it. ``forward`` returns raw outputs::

    {"cls_logits": [B, N, C], "bbox_regression": [B, N, 4], "anchors": [N, 4] (input px),
     "anchors_per_level": [N_P3, N_P4, N_P5] (counts), "image_size": (H, W)}

column c of ``cls_logits`` is label c + 1 (0 = rice, 1 = weed). Images are expected
ImageNet-normalised, [B, 3, H, W] (any H, W; anchors follow the feature-map sizes).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from agrinav.config import check
from agrinav.perception.thresholds import NMS_IOU

from .anchors import OCTAVE_SCALES, AnchorGenerator, params_from_kwargs
from .box_coder import BoxCoder, BoxCoderParams
from .losses import DenseLossParams, dense_detection_loss
from .matcher import MatcherParams, make_matcher
from .postprocess import DEFAULT_PRE_NMS_TOP_K, postprocess_detections


@dataclass
class DenseDetectorParams:
    """Anchors, assignment and loss of a dense detector (fields shared by WeedDet and lightweight)."""

    num_classes: int = 2  # count; class columns (label c+1 in column c; 1 = rice, 2 = weed)
    input_size: Any = 512  # px; nominal network input, int (square) or [h, w]; anchors follow the real input
    anchor_sizes: Any = None  # px; None (use base_scale), a flat list (same at every level) or one list per level
    anchor_base_scale: float = 4.0  # 1; anchor size = base_scale * stride * octave scale when anchor_sizes is None
    anchor_octave_scales: tuple[float, ...] = OCTAVE_SCALES  # 1; octave multipliers
    anchor_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)  # 1; aspect ratios h/w
    anchor_center_offset: float = 0.5  # cells; anchor centre = (index + offset) * stride
    fg_iou_threshold: float = 0.5  # IoU; positive at >= this
    bg_iou_threshold: float = 0.4  # IoU; negative below this, ignored between
    allow_low_quality_matches: bool = True  # each box keeps its best anchor(s) as positive
    assigner: str = "iou"  # iou (the thresholds above, the spec's) | atss (adaptive per box; docs/MODELS.md)
    atss_topk: int = 9  # anchor positions per level that ATSS takes as each box's candidates
    cls_loss: str = "vfl"  # vfl | focal | bce
    class_weights: tuple[float, ...] = (1.0, 1.0)  # 1; classification weight per column (rice, weed)
    vfl_alpha: float = 0.75  # 1; VariFocal alpha
    vfl_gamma: float = 2.0  # 1; VariFocal gamma
    focal_alpha: float = 0.25  # 1; focal alpha
    focal_gamma: float = 2.0  # 1; focal gamma
    smooth_l1_beta: float = 1.0  # delta units; SmoothL1 switch point
    cls_weight: float = 1.0  # 1; classification term weight
    smooth_l1_weight: float = 1.0  # 1; SmoothL1 term weight (lambda)
    giou_weight: float = 1.0  # 1; GIoU term weight
    cross_class_weight: float = 0.0  # 1; cross-class term weight: other classes' scores near a box pushed to 0 (0 off; docs/MODELS.md)
    box_coder_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)  # 1; delta weights

    def validate(self) -> None:
        check(self.num_classes >= 1, "num_classes", "must be >= 1")
        size = self.input_size
        ok = (isinstance(size, int) and size >= 32) or (
            isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(s, int) and s >= 32 for s in size))
        check(ok, "input_size", "must be an int >= 32 or [h, w]")
        check(len(self.class_weights) == self.num_classes, "class_weights", "need one weight per class column")
        self.loss_params().validate()
        self.matcher_params().validate()
        BoxCoderParams(tuple(self.box_coder_weights)).validate()

    def loss_params(self) -> DenseLossParams:
        return DenseLossParams(cls_loss=self.cls_loss, class_weights=tuple(self.class_weights),
                               vfl_alpha=self.vfl_alpha, vfl_gamma=self.vfl_gamma, focal_alpha=self.focal_alpha,
                               focal_gamma=self.focal_gamma, smooth_l1_beta=self.smooth_l1_beta,
                               cls_weight=self.cls_weight, smooth_l1_weight=self.smooth_l1_weight,
                               giou_weight=self.giou_weight, cross_class_weight=self.cross_class_weight)

    def matcher_params(self) -> MatcherParams:
        return MatcherParams(high_threshold=self.fg_iou_threshold, low_threshold=self.bg_iou_threshold,
                             allow_low_quality_matches=self.allow_low_quality_matches, assigner=self.assigner,
                             atss_topk=self.atss_topk)

    def anchor_params(self, strides=(8, 16, 32)):
        """The anchor layout at the backbone's ``strides``; a bad value is refused naming its model option
        (``anchor_sizes``, not AnchorParams' ``sizes``), e.g. per-level sizes for another number of levels."""
        from agrinav.config import ConfigError

        try:
            return params_from_kwargs(strides, self.anchor_sizes, self.anchor_base_scale, self.anchor_octave_scales,
                                      self.anchor_ratios, self.anchor_center_offset)
        except ConfigError as e:
            if e.key in ("sizes", "base_scale", "octave_scales", "ratios", "center_offset"):
                raise ConfigError(f"anchor_{e.key}", e.message) from None
            raise


def params_to_config(params) -> dict:
    """Dataclass -> plain dict (lists for tuples) safe for ``torch.load(weights_only=True)``."""
    def plain(v):
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v
    return {f.name: plain(getattr(params, f.name)) for f in dataclasses.fields(params)}


def make_params(cls, defaults: dict, kwargs: dict):
    """Build a params dataclass from preset defaults overridden by build kwargs (unknown keys raise)."""
    from agrinav.config import ConfigError
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(kwargs) - names, key=str)
    if unknown:
        raise ConfigError(unknown[0], f"unknown model option (known: {', '.join(sorted(names))})")
    merged = {**defaults, **kwargs}
    for k, v in merged.items():
        if isinstance(v, (list, tuple)):
            # tuples inside the dataclass, lists in the saved config
            merged[k] = tuple(tuple(x) if isinstance(x, (list, tuple)) else x for x in v)
    p = cls(**merged)
    p.validate()
    return p


class Detector(nn.Module):
    """Base class: ``name``, ``config``, ``forward``, ``loss``, ``postprocess`` (the contract)."""

    name: str = "detector"

    def __init__(self):
        super().__init__()
        self.config: dict = {}

    def postprocess(self, outputs: dict, score_thresholds: dict | float | None = None, nms_iou: float = NMS_IOU,
                    max_detections: int = 100,
                    pre_nms_top_k: int | None = DEFAULT_PRE_NMS_TOP_K) -> list[dict]:
        """Per-image detections {"boxes", "scores", "labels"} (see :mod:`.postprocess`); ``score_thresholds``
        None means the deployment thresholds (rice 0.25, weed 0.15)."""
        return postprocess_detections(outputs["cls_logits"], outputs["bbox_regression"], outputs["anchors"],
                                      outputs["image_size"], self.box_coder, score_thresholds, nms_iou,
                                      max_detections, pre_nms_top_k)

    @torch.no_grad()
    def predict(self, images: Tensor, **kwargs) -> list[dict]:
        """Eval-mode forward + postprocess (restores the training flag)."""
        was = self.training
        self.eval()
        try:
            return self.postprocess(self(images), **kwargs)
        finally:
            self.train(was)


class DenseDetector(Detector):
    """Backbone -> FPN -> shared dense head with anchors, matcher, box coder and loss."""

    def __init__(self, name: str, params: DenseDetectorParams, backbone: nn.Module, fpn: nn.Module,
                 head: nn.Module, strides=(8, 16, 32)):
        super().__init__()
        self.name = name
        self.params = params
        self.config = params_to_config(params)
        self.backbone = backbone
        self.fpn = fpn
        self.head = head
        self.anchor_generator = AnchorGenerator(params.anchor_params(strides))
        self.box_coder = BoxCoder(BoxCoderParams(tuple(params.box_coder_weights)))
        self.matcher = make_matcher(params.matcher_params(), self.anchor_generator.num_anchors_per_location)
        self.loss_params = params.loss_params()

    def forward(self, images: Tensor) -> dict:
        feats = self.fpn(self.backbone(images))
        cls_logits, bbox_regression = self.head(feats)
        sizes = [f.shape[-2:] for f in feats]
        anchors = self.anchor_generator(sizes, device=images.device, dtype=images.dtype)
        a = self.anchor_generator.num_anchors_per_location
        return {"cls_logits": cls_logits, "bbox_regression": bbox_regression, "anchors": anchors,
                "anchors_per_level": [int(h) * int(w) * a for h, w in sizes],
                "image_size": (int(images.shape[-2]), int(images.shape[-1]))}

    def loss(self, outputs: dict, targets: list[dict]) -> dict[str, Tensor]:
        """{"loss": total, "cls", "smooth_l1", "giou", "cross_class", "num_pos"} (see :func:`.losses.dense_detection_loss`)."""
        return dense_detection_loss(outputs, targets, self.box_coder, self.matcher, self.loss_params)

    def component_parameters(self) -> dict[str, int]:
        from .layers import count_parameters
        return {"backbone": count_parameters(self.backbone), "fpn": count_parameters(self.fpn),
                "head": count_parameters(self.head), "total": count_parameters(self)}
