"""Baseline: torchvision ``retinanet_resnet50_fpn`` (random init, nothing downloaded) behind our interface.

The torchvision model's own resize/normalise transform is bypassed (the data layer already resizes
and ImageNet-normalises), so ``forward`` runs backbone (ResNet-50 + FPN P3-P7) and
``RetinaNetHead`` directly and returns their outputs with the torchvision anchors (sizes 32-512 px x
octaves x ratios 0.5/1/2, 9 per cell). The head is built with ``num_classes=2`` columns (column 0 =
rice, 1 = weed, no background slot), so ``loss`` passes ``labels - 1`` to torchvision's
``compute_loss`` (Matcher 0.5/0.4 with low-quality matches, sigmoid focal loss, L1 box loss).
Post-processing is ours (same as every model; torchvision's box coder weights are (1, 1, 1, 1)).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from agrinav.config import check

from .box_coder import BoxCoder
from .detector import Detector, make_params, params_to_config


@dataclass
class RetinaNetParams:
    """torchvision RetinaNet baseline options."""

    num_classes: int = 2  # count; class columns (label c+1 in column c)
    input_size: object = 512  # px; nominal network input, int or [h, w]
    fg_iou_threshold: float = 0.5  # IoU; positive at >= this
    bg_iou_threshold: float = 0.4  # IoU; negative below this

    def validate(self) -> None:
        check(self.num_classes >= 1, "num_classes", "must be >= 1")
        check(0 <= self.bg_iou_threshold <= self.fg_iou_threshold <= 1, "bg_iou_threshold",
              "need 0 <= bg_iou_threshold <= fg_iou_threshold <= 1")


class RetinaNetBaseline(Detector):
    """torchvision RetinaNet-ResNet50-FPN wrapped to the detector contract."""

    def __init__(self, **kwargs):
        super().__init__()
        from torchvision.models.detection import retinanet_resnet50_fpn

        self.name = "retinanet"
        self.params = make_params(RetinaNetParams, {}, kwargs)
        self.config = params_to_config(self.params)
        self.model = retinanet_resnet50_fpn(weights=None, weights_backbone=None, num_classes=self.params.num_classes,
                                            fg_iou_thresh=self.params.fg_iou_threshold,
                                            bg_iou_thresh=self.params.bg_iou_threshold)
        self.box_coder = BoxCoder()

    def forward(self, images: Tensor) -> dict:
        from torchvision.models.detection.image_list import ImageList

        feats = list(self.model.backbone(images).values())
        head = self.model.head(feats)
        size = (int(images.shape[-2]), int(images.shape[-1]))
        anchors = self.model.anchor_generator(ImageList(images[:1], [size]), feats)[0]
        return {"cls_logits": head["cls_logits"], "bbox_regression": head["bbox_regression"], "anchors": anchors,
                "image_size": size}

    def loss(self, outputs: dict, targets: list[dict]) -> dict[str, Tensor]:
        """torchvision's RetinaNet loss: {"loss", "cls" (focal), "l1" (box L1)}.

        torchvision's loss has no ignore regions: difficult boxes (``target["difficult"]``) are left out,
        so their anchors count as background."""
        device = outputs["cls_logits"].device
        tv_targets = []
        for t in targets:
            boxes = torch.as_tensor(t["boxes"], dtype=torch.float32, device=device).reshape(-1, 4)
            labels = torch.as_tensor(t["labels"], dtype=torch.int64, device=device).reshape(-1) - 1
            if t.get("difficult") is not None:
                keep = ~torch.as_tensor(t["difficult"], dtype=torch.bool, device=device).reshape(-1)
                boxes, labels = boxes[keep], labels[keep]
            tv_targets.append({"boxes": boxes, "labels": labels})
        n = self.params.num_classes
        for t in tv_targets:
            if t["labels"].numel() and (t["labels"].min() < 0 or t["labels"].max() >= n):
                raise ValueError(f"labels must be in 1..{n}")
        anchors = [outputs["anchors"]] * len(targets)
        losses = self.model.compute_loss(
            tv_targets, {"cls_logits": outputs["cls_logits"], "bbox_regression": outputs["bbox_regression"]}, anchors)
        total = losses["classification"] + losses["bbox_regression"]
        return {"loss": total, "cls": losses["classification"].detach(), "l1": losses["bbox_regression"].detach()}

    def component_parameters(self) -> dict[str, int]:
        from .layers import count_parameters
        bb = self.model.backbone
        return {"backbone": count_parameters(bb.body), "fpn": count_parameters(bb.fpn),
                "head": count_parameters(self.model.head), "total": count_parameters(self)}
