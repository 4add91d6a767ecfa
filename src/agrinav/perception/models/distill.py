"""Dense knowledge distillation: a student detector learns from a teacher's outputs on the same anchors.

A trained teacher (a wider model, or one trained longer on a GPU) scores every anchor of the image the
student sees. Where both detectors share the anchor layout (same strides, sizes, ratios and input),
each student anchor gets the teacher's class probabilities and box deltas as soft targets, beside the
ground truth. With :math:`z` the student's logits, :math:`p = \\sigma(z)`, :math:`q` the teacher's
probabilities (its flip-TTA average when ``tta`` is set: :mod:`.tta`), :math:`t`, :math:`\\tau` the
student's and teacher's deltas, :math:`w_c` the class weights and :math:`N` the batch's positive
anchors of the ground-truth assignment (at least 1, the normalisation of every other term):

.. math::
    L_{kd,cls} = \\frac{1}{N} \\sum_{a, c} w_c\\, |p_{a,c} - q_{a,c}|^{\\gamma}\\,
                 \\mathrm{BCE}(z_{a,c}, q_{a,c})

    L_{kd,box} = \\frac{1}{N} \\sum_{a:\\ \\max_c q_{a,c} \\ge s_{min}} \\max_c q_{a,c}\\,
                 \\mathrm{SmoothL1}_\\beta(t_a - \\tau_a)

    L = L_{gt} + \\lambda\\, (L_{kd,cls} + \\mu\\, L_{kd,box})

The classification term is the quality focal loss of Li et al. (Generalized Focal Loss, NeurIPS 2020)
with the teacher's probability as its soft label: the factor :math:`|p - q|^{\\gamma}` spends the loss
where the two disagree, so the many background anchors on which both are near 0 cost little. The box
term follows the teacher only where it sees an object (:math:`\\max_c q \\ge s_{min}`), weighted by
how sure it is; elsewhere its deltas mean nothing. This is output ("logit") distillation of dense
detectors as in Zheng et al. (Localization Distillation, CVPR 2022), on the anchors the two share:
no feature adaptation layers, so the student's architecture and speed are unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


class DistillError(ValueError):
    """A teacher whose outputs cannot teach this student (another anchor layout or class count).

    The box coding must match too (``box_coder_weights``): ``agrinav.perception.train.load_teacher``
    compares the two models' coders, which their outputs do not carry."""


def check_compatible(student_out: dict, teacher_out: dict) -> None:
    """DistillError unless the two detectors' outputs lie on the same anchors with the same classes."""
    sa, ta = student_out["anchors"], teacher_out["anchors"]
    if tuple(sa.shape) != tuple(ta.shape):
        raise DistillError(f"the teacher has {ta.shape[0]} anchors at this input, the student {sa.shape[0]}: "
                           f"distillation needs the same strides, anchor sizes and ratios")
    if not torch.allclose(sa.float(), ta.to(sa.device).float(), atol=1e-3):
        worst = float((sa.float() - ta.to(sa.device).float()).abs().max())
        raise DistillError(f"the teacher's anchors differ from the student's (by up to {worst:.1f} px): "
                           f"distillation needs the same anchor sizes, ratios and centre offset")
    sc, tc = student_out["cls_logits"].shape[-1], teacher_out["cls_logits"].shape[-1]
    if sc != tc:
        raise DistillError(f"the teacher scores {tc} classes, the student {sc}")


def distill_loss(student_out: dict, teacher_out: dict, normalizer: Tensor | float, gamma: float = 2.0,
                 box_min_score: float = 0.1, class_weights: Tensor | None = None,
                 smooth_l1_beta: float = 1.0) -> dict[str, Tensor]:
    """``{"distill_cls", "distill_box"}`` (the module docstring's terms, unweighted by lambda and mu).

    ``teacher_out``: the teacher's ``cls_logits`` [B, N, C] and ``bbox_regression`` [B, N, 4] on the
    student's input (detached here); ``normalizer``: the ground-truth positives N of the batch;
    ``gamma``, ``box_min_score``: the docstring's gamma (0 or >= 1: between, the slope of |p - q|^gamma is
    infinite where the two agree) and s_min; ``class_weights``: w_c, one per column.
    """
    z = student_out["cls_logits"]
    if z.dtype in (torch.float16, torch.bfloat16):  # sums over ~10^5 anchors: in fp32
        z = z.float()
    q = torch.sigmoid(teacher_out["cls_logits"].detach().to(z.dtype))
    p = torch.sigmoid(z)
    cls = F.binary_cross_entropy_with_logits(z, q, reduction="none")
    if gamma > 0:
        cls = cls * (p - q).abs().pow(gamma)
    if class_weights is not None:
        cls = cls * class_weights.to(cls)
    norm = torch.as_tensor(normalizer, dtype=z.dtype, device=z.device).clamp(min=1.0)
    conf = q.max(dim=-1).values  # [B, N]
    w = torch.where(conf >= box_min_score, conf, torch.zeros_like(conf))
    t = student_out["bbox_regression"].to(z.dtype)
    tau = teacher_out["bbox_regression"].detach().to(z.dtype)
    box = F.smooth_l1_loss(t, tau, beta=smooth_l1_beta, reduction="none").sum(-1) * w
    return {"distill_cls": cls.sum() / norm, "distill_box": box.sum() / norm}
