"""Flip test-time augmentation (TTA) for the dense detectors: the network runs on the image and on its
mirror images, and each anchor's outputs are averaged before post-processing.

A mirror of the input mirrors the anchor grid onto itself when every pyramid level's cells tile the
input exactly (input side divisible by the level's stride) and the anchors sit at the cells' centres
(``center_offset`` 0.5): cell ``j`` of a row of ``w`` cells, centre ``(j + 0.5) s``, mirrors onto cell
``w - 1 - j``, and the anchor shapes of a cell are symmetric under a flip. So the outputs of a flipped
pass, flipped back over the cells, are the same anchors' outputs, except that the box deltas'
centre offsets change sign along the flipped axis (the box coder's ``t_x = w_x (g_x - a_x) / a_w``:
mirroring negates ``g_x - a_x``; ``t_w``, ``t_h`` are unchanged). For the ``K`` passes,

.. math::
    p_a = \\frac{1}{K} \\sum_k \\sigma(z_a^{(k)}), \\qquad t_a = \\frac{1}{K} \\sum_k M_k t_a^{(k)},

with :math:`z` the class logits, :math:`\\sigma` the sigmoid and :math:`M_k` the sign flips; the
averaged probabilities go back as logits, :math:`\\mathrm{logit}(p_a)`, so that the post-processing
(thresholds, NMS, the cap) runs unchanged. This averages what one would get from an ensemble of the
model and its mirror twins, at K times the network's cost (``docs/DETECTION.md``, "Test-time
augmentation", has the measured gain and cost).

Transposition (rotating by 90 degrees) is not offered: the synthetic fields' rice rows and oblique
views have a direction, and a transposing pass lowered AP50 on ``synthetic:999:200`` (an ad-hoc probe
recorded in DETECTION.md).
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

#: The TTA modes: name -> the (horizontal flip, vertical flip) of each pass; "none" is the plain pass.
FLIP_MODES: dict[str, tuple[tuple[bool, bool], ...]] = {
    "none": ((False, False),),
    "hflip": ((False, False), (True, False)),
    "flips": ((False, False), (True, False), (False, True), (True, True)),
}


class TTAError(ValueError):
    """A model or an input size that flip TTA cannot mirror exactly (the message says why)."""


def tta_layout(model, height: int, width: int) -> tuple[list[tuple[int, int]], int]:
    """``(level_sizes, anchors_per_cell)`` of ``model`` (a DenseDetector) at an input of ``height`` x
    ``width``: the cells of each pyramid level, row-major as the head flattens them. TTAError where the
    flip would not map the anchor grid onto itself."""
    from .anchors import AnchorGenerator
    from .box_coder import BoxCoder

    gen, coder = getattr(model, "anchor_generator", None), getattr(model, "box_coder", None)
    if not isinstance(gen, AnchorGenerator) or not isinstance(coder, BoxCoder):
        raise TTAError(f"flip TTA needs one of agrinav's dense detectors (weeddet, lightweight, lightweight_ds), "
                       f"not {getattr(model, 'name', type(model).__name__)}")
    p = gen.params
    if abs(p.center_offset - 0.5) > 1e-9:
        raise TTAError(f"flip TTA needs anchors at the cells' centres (center_offset 0.5, got {p.center_offset})")
    bad = [s for s in p.strides if height % s or width % s]
    if bad:
        m = max(p.strides)
        near = sorted({max(m, v // m * m) for v in (width, height)} | {(v // m + 1) * m for v in (width, height)})
        raise TTAError(f"flip TTA needs an input whose sides divide by every stride ({', '.join(map(str, p.strides))}); "
                       f"{width} x {height} px does not divide by {bad[0]}: use multiples of {m} "
                       f"(e.g. {' or '.join(map(str, near[:2]))})")
    return [(height // s, width // s) for s in p.strides], gen.num_anchors_per_location


def unflip(outputs: dict, levels: Sequence[tuple[int, int]], anchors_per_cell: int, hflip: bool,
           vflip: bool) -> tuple[Tensor, Tensor]:
    """The class logits [B, N, C] and box deltas [B, N, 4] of a pass on a flipped input, put back in the
    unflipped input's anchor order (the deltas' centre offsets negated along each flipped axis)."""
    logits, deltas = outputs["cls_logits"], outputs["bbox_regression"]
    b, n_total = logits.shape[:2]
    if sum(h * w for h, w in levels) * anchors_per_cell != n_total:
        raise TTAError(f"the model gave {n_total} anchors, its pyramid levels {list(levels)} hold "
                       f"{sum(h * w for h, w in levels) * anchors_per_cell}")
    dims = ([2] if hflip else []) + ([1] if vflip else [])  # [B, H, W, A, .]: W is dim 2, H dim 1
    out_c, out_d, i = [], [], 0
    for h, w in levels:
        n = h * w * anchors_per_cell
        c = logits[:, i:i + n].reshape(b, h, w, anchors_per_cell, -1)
        d = deltas[:, i:i + n].reshape(b, h, w, anchors_per_cell, 4)
        if dims:
            c, d = c.flip(dims), d.flip(dims)
            sign = torch.tensor([-1.0 if hflip else 1.0, -1.0 if vflip else 1.0, 1.0, 1.0], dtype=d.dtype,
                                device=d.device)
            d = d * sign
        out_c.append(c.reshape(b, n, -1))
        out_d.append(d.reshape(b, n, 4))
        i += n
    return torch.cat(out_c, 1), torch.cat(out_d, 1)


def flip_tta(run: Callable[[Tensor], dict], images: Tensor, model, mode: str = "flips") -> dict:
    """``run(images)``'s outputs (a dict with ``cls_logits`` and ``bbox_regression``, as the dense
    detectors return them; ``run`` may be the PyTorch model or an onnxruntime call) averaged over the
    passes of ``mode`` (:data:`FLIP_MODES`) as the module docstring says; the other keys come from the
    plain pass. ``model``: the PyTorch detector whose anchor layout the outputs follow."""
    if mode not in FLIP_MODES:
        raise TTAError(f"TTA mode {mode!r}: must be one of {', '.join(FLIP_MODES)}")
    passes = FLIP_MODES[mode]
    if len(passes) == 1:
        return run(images)
    levels, per_cell = tta_layout(model, int(images.shape[-2]), int(images.shape[-1]))
    prob_sum, delta_sum, plain = None, None, None
    for hflip, vflip in passes:
        dims = ([3] if hflip else []) + ([2] if vflip else [])
        out = run(torch.flip(images, dims) if dims else images)
        plain = out if plain is None else plain
        logits, deltas = unflip(out, levels, per_cell, hflip, vflip)
        p = torch.sigmoid(logits.float())
        prob_sum = p if prob_sum is None else prob_sum + p
        delta_sum = deltas.float() if delta_sum is None else delta_sum + deltas.float()
    k = float(len(passes))
    eps = 1e-6
    return {**plain, "cls_logits": torch.logit((prob_sum / k).clamp(eps, 1.0 - eps)),
            "bbox_regression": delta_sum / k}
