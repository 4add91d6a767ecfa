"""Anchor-relative box encoding (Faster R-CNN / RetinaNet parameterisation).

For an anchor with centre :math:`(a_x, a_y)` and size :math:`(a_w, a_h)` and a box with
centre :math:`(g_x, g_y)` and size :math:`(g_w, g_h)` (widths are ``x2 - x1``, no +1):

.. math::
    t_x = w_x (g_x - a_x) / a_w, \\quad t_y = w_y (g_y - a_y) / a_h, \\quad
    t_w = w_w \\log(g_w / a_w), \\quad t_h = w_h \\log(g_h / a_h)

Decoding inverts this; :math:`t_w, t_h` are clamped at :math:`\\log(1000/16)` before the
exponential (torchvision's ``bbox_xform_clip``) so an untrained head cannot overflow.
Same equations as ``torchvision.models.detection._utils.BoxCoder``, on flat [N, 4] tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from agrinav.config import check


@dataclass
class BoxCoderParams:
    """Box-delta encoding."""

    weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)  # 1; (w_x, w_y, w_w, w_h) delta weights
    clip: float = math.log(1000.0 / 16.0)  # 1; max |t_w|, |t_h| before exp when decoding

    def validate(self) -> None:
        check(len(self.weights) == 4 and all(w > 0 for w in self.weights), "weights", "need 4 positive weights")
        check(self.clip > 0, "clip", "must be > 0")


def _cxcywh(b: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    w = b[..., 2] - b[..., 0]
    h = b[..., 3] - b[..., 1]
    return b[..., 0] + 0.5 * w, b[..., 1] + 0.5 * h, w, h


class BoxCoder:
    """Encode boxes as deltas relative to anchors and decode deltas back to xyxy boxes."""

    def __init__(self, params: BoxCoderParams | None = None):
        self.params = params or BoxCoderParams()
        self.params.validate()

    def encode(self, boxes: Tensor, anchors: Tensor) -> Tensor:
        """Deltas [..., 4] of ``boxes`` [..., 4] w.r.t. ``anchors`` [..., 4] (both xyxy)."""
        wx, wy, ww, wh = self.params.weights
        gx, gy, gw, gh = _cxcywh(boxes)
        ax, ay, aw, ah = _cxcywh(anchors)
        eps = torch.finfo(boxes.dtype).eps
        gw = gw.clamp(min=eps)
        gh = gh.clamp(min=eps)
        return torch.stack([wx * (gx - ax) / aw, wy * (gy - ay) / ah,
                            ww * torch.log(gw / aw), wh * torch.log(gh / ah)], dim=-1)

    def decode(self, deltas: Tensor, anchors: Tensor) -> Tensor:
        """Boxes [..., 4] (xyxy) from ``deltas`` [..., 4] and ``anchors`` [..., 4]."""
        wx, wy, ww, wh = self.params.weights
        anchors = anchors.to(deltas.dtype)
        ax, ay, aw, ah = _cxcywh(anchors)
        dx = deltas[..., 0] / wx
        dy = deltas[..., 1] / wy
        dw = (deltas[..., 2] / ww).clamp(max=self.params.clip)
        dh = (deltas[..., 3] / wh).clamp(max=self.params.clip)
        cx = dx * aw + ax
        cy = dy * ah + ay
        w = torch.exp(dw) * aw
        h = torch.exp(dh) * ah
        return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)
