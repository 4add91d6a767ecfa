"""The cross-class term (``cross_class_weight``): other classes' scores near a box pushed to 0."""

import pytest
import torch
import torch.nn.functional as F

from agrinav.config import ConfigError
from agrinav.perception.models import build_model
from agrinav.perception.models.box_coder import BoxCoder
from agrinav.perception.models.losses import (DenseLossParams, cross_class_loss, cross_class_mask,
                                              dense_detection_loss)
from agrinav.perception.models.matcher import Matcher

RICE, WEED = 1, 2  # labels; columns 0 and 1

# a weed box at the origin, a rice box at (20, 20); anchors on each, one between both, one far away
BOXES = torch.tensor([[0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
LABELS = torch.tensor([WEED, RICE])
ANCHORS = torch.tensor([
    [0.0, 0.0, 10.0, 10.0],    # 0: on the weed (IoU 1)
    [0.0, 0.0, 10.0, 14.0],    # 1: near the weed (IoU 0.71)
    [20.0, 20.0, 30.0, 30.0],  # 2: on the rice plant
    [100.0, 100.0, 110.0, 110.0],  # 3: far from both
    [0.0, 0.0, 30.0, 30.0],    # 4: around both (IoU 0.11 with each): near neither
    [0.0, 0.0, 4.0, 4.0],      # 5: inside the weed, IoU 0.16: only near through the pos argument
])


def test_mask_takes_the_other_class_column_of_anchors_near_a_box():
    m = cross_class_mask(BOXES, LABELS, ANCHORS, 2, near_iou=0.4)
    assert m.tolist() == [[True, False], [True, False], [False, True], [False, False], [False, False],
                          [False, False]]


def test_a_low_quality_positive_counts_as_near():
    m = cross_class_mask(BOXES, LABELS, ANCHORS, 2, 0.4, pos=torch.tensor([5]), pos_cols=torch.tensor([WEED - 1]))
    assert m[5].tolist() == [True, False]


def test_an_anchor_near_boxes_of_both_classes_is_left_alone():
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 12.0]])  # a weed and a rice plant, one spot
    m = cross_class_mask(boxes, torch.tensor([WEED, RICE]), ANCHORS[:2], 2, 0.4)
    assert not m.any()


def test_no_boxes_no_pairs():
    m = cross_class_mask(torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64), ANCHORS, 2, 0.4)
    assert m.shape == (6, 2) and not m.any()


def test_loss_is_softplus_of_the_masked_logits():
    logits = torch.randn(6, 2)
    m = cross_class_mask(BOXES, LABELS, ANCHORS, 2, 0.4)
    expected = F.softplus(logits[m]).sum()  # -log(1 - sigmoid(x))
    assert float(cross_class_loss(logits, BOXES, LABELS, ANCHORS, 0.4)) == pytest.approx(float(expected))
    p = torch.sigmoid(logits[m])
    assert float(expected) == pytest.approx(float(-torch.log1p(-p).sum()), rel=1e-5)


def _dense(weight: float, logits: torch.Tensor):
    outputs = {"cls_logits": logits, "bbox_regression": torch.zeros(1, 6, 4, requires_grad=True), "anchors": ANCHORS}
    targets = [{"boxes": BOXES, "labels": LABELS}]
    return dense_detection_loss(outputs, targets, BoxCoder(), Matcher(),
                                DenseLossParams(cls_loss="focal", cross_class_weight=weight))


def test_off_by_default_and_added_with_its_weight():
    assert DenseLossParams().cross_class_weight == 0.0
    logits = torch.full((1, 6, 2), -1.0)
    off, on = _dense(0.0, logits), _dense(2.0, logits)
    npos = float(on["num_pos"])
    m = cross_class_mask(BOXES, LABELS, ANCHORS, 2, 0.4)
    term = float(F.softplus(torch.full((int(m.sum()),), -1.0)).sum()) / npos
    assert float(on["cross_class"]) == pytest.approx(term)
    assert float(on["loss"].detach()) == pytest.approx(float(off["loss"].detach()) + 2.0 * term)
    # the other terms are untouched
    for k in ("cls", "smooth_l1", "giou", "num_pos"):
        assert float(on[k]) == pytest.approx(float(off[k]))


def test_gradient_lowers_the_rice_score_on_the_weed_and_only_there():
    """The extra gradient falls on the masked pairs only, and points towards a lower score (d/dx softplus = p)."""
    grads = []
    for w in (0.0, 1.0):
        logits = torch.zeros(1, 6, 2, requires_grad=True)
        _dense(w, logits)["loss"].backward()
        grads.append(logits.grad[0].clone())
    extra = grads[1] - grads[0]
    m = cross_class_mask(BOXES, LABELS, ANCHORS, 2, 0.4)
    assert (extra[m] > 0).all()  # gradient descent lowers these logits
    assert torch.all(extra[~m] == 0)


def test_a_negative_weight_is_refused():
    with pytest.raises(ConfigError, match="cross_class_weight"):
        DenseLossParams(cross_class_weight=-0.5).validate()
    with pytest.raises(ConfigError, match="cross_class_weight"):
        build_model("lightweight_ds", cross_class_weight=-1.0)


def test_a_model_trains_with_it():
    model = build_model("lightweight_ds", input_size=64, cross_class_weight=1.0)
    model.train()
    x = torch.rand(1, 3, 64, 64)
    target = [{"boxes": torch.tensor([[8.0, 8.0, 40.0, 40.0]]), "labels": torch.tensor([WEED])}]
    losses = model.loss(model(x), target)
    assert float(losses["cross_class"]) > 0
    losses["loss"].backward()
