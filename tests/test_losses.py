"""Detection losses: VariFocal (published form), weighted BCE, GIoU, and the dense loss assembly."""

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torchvision.ops import box_iou, generalized_box_iou

from agrinav.perception.models.box_coder import BoxCoder
from agrinav.perception.models.losses import (DenseLossParams, dense_detection_loss, elementwise_box_iou,
                                              giou_loss, varifocal_loss, weighted_bce_loss)
from agrinav.perception.models.matcher import Matcher


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def vfl_formula(p: float, q: float, alpha: float = 0.75, gamma: float = 2.0) -> float:
    if q > 0:
        return -q * (q * math.log(p) + (1 - q) * math.log(1 - p))
    return -alpha * p ** gamma * math.log(1 - p)


@pytest.mark.parametrize("p,q", [(0.8, 0.7), (0.3, 0.9), (0.5, 1.0), (0.3, 0.0), (0.9, 0.0), (0.01, 0.0)])
def test_vfl_matches_published_formula(p, q):
    got = varifocal_loss(torch.tensor([logit(p)], dtype=torch.float64), torch.tensor([q], dtype=torch.float64))
    assert float(got) == pytest.approx(vfl_formula(p, q), rel=1e-9)


def test_vfl_positive_not_focal_downweighted_and_negative_gradient():
    # a positive with q = 1 is plain -log p (no (1-p)^gamma factor, unlike focal loss)
    got = varifocal_loss(torch.tensor([logit(0.9)]), torch.tensor([1.0]))
    assert float(got) == pytest.approx(-math.log(0.9), rel=1e-5)
    # negative: d/dx [-alpha p^g log(1-p)] with the p^g factor differentiated too (mmdet: not detached)
    x = torch.tensor([logit(0.6)], dtype=torch.float64, requires_grad=True)
    varifocal_loss(x, torch.zeros(1, dtype=torch.float64)).sum().backward()
    p = 0.6
    a, g = 0.75, 2.0
    dldp = -a * (g * p ** (g - 1) * math.log(1 - p) - p ** g / (1 - p))
    assert float(x.grad) == pytest.approx(dldp * p * (1 - p), rel=1e-9)


def test_weighted_bce_column_weights():
    logits = torch.tensor([[0.3, -1.0], [2.0, 0.5]])
    targets = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    plain = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    got = weighted_bce_loss(logits, targets, torch.tensor([1.0, 3.0]))
    torch.testing.assert_close(got[:, 0], plain[:, 0])
    torch.testing.assert_close(got[:, 1], 3.0 * plain[:, 1])


box_st = st.tuples(st.floats(0, 200), st.floats(0, 200), st.floats(0.5, 100), st.floats(0.5, 100))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(box_st, box_st), min_size=1, max_size=10))
def test_giou_loss_against_torchvision_giou(pairs):
    a = torch.tensor([[x, y, x + w, y + h] for (x, y, w, h), _ in pairs], dtype=torch.float64)
    b = torch.tensor([[x, y, x + w, y + h] for _, (x, y, w, h) in pairs], dtype=torch.float64)
    expected = 1.0 - torch.diag(generalized_box_iou(a, b))
    torch.testing.assert_close(giou_loss(a, b), expected, atol=1e-5, rtol=1e-6)  # torchvision eps 1e-7
    torch.testing.assert_close(elementwise_box_iou(a, b), torch.diag(box_iou(a, b)), atol=1e-7, rtol=1e-7)


def _three_anchor_case(cls_loss: str, **kw):
    """gt weed box; anchor 0 IoU 0.64 (positive), anchor 1 IoU 0.45 (ignored), anchor 2 far (negative)."""
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    anchors = torch.tensor([[0.0, 0.0, 8.0, 8.0], [0.0, 0.0, 10.0, 4.5], [50.0, 50.0, 60.0, 60.0]])
    p = torch.tensor([[0.3, 0.6], [0.7, 0.8], [0.2, 0.4]], dtype=torch.float32)
    outputs = {"cls_logits": torch.log(p / (1 - p))[None].requires_grad_(True),
               "bbox_regression": torch.zeros(1, 3, 4, requires_grad=True), "anchors": anchors}
    targets = [{"boxes": gt, "labels": torch.tensor([2])}]
    params = DenseLossParams(cls_loss=cls_loss, **kw)
    return dense_detection_loss(outputs, targets, BoxCoder(), Matcher(), params), p, outputs


def test_dense_vfl_positive_negative_ignored():
    losses, p, _ = _three_anchor_case("vfl", class_weights=(1.0, 1.0))
    q = 0.64  # decoded box (zero deltas) = anchor 0, IoU with the gt = 64/100
    expected = (vfl_formula(0.6, q)  # anchor 0, weed column: positive with target q
                + vfl_formula(0.3, 0.0)  # anchor 0, rice column: negative
                + vfl_formula(0.2, 0.0) + vfl_formula(0.4, 0.0))  # anchor 2 negative; anchor 1 ignored
    assert float(losses["num_pos"]) == 1.0
    assert float(losses["cls"]) == pytest.approx(expected, rel=1e-5)
    # regression: SmoothL1 of encoded target deltas, GIoU of the decoded (anchor) box
    t = BoxCoder().encode(torch.tensor([[0.0, 0.0, 10.0, 10.0]]), torch.tensor([[0.0, 0.0, 8.0, 8.0]]))
    assert float(losses["smooth_l1"]) == pytest.approx(float(F.smooth_l1_loss(torch.zeros(1, 4), t, reduction="sum")),
                                                       rel=1e-5)
    assert float(losses["giou"]) == pytest.approx(1 - 0.64, rel=1e-5)
    assert float(losses["loss"].detach()) == pytest.approx(float(losses["cls"] + losses["smooth_l1"] + losses["giou"]),
                                                  rel=1e-6)


def test_dense_bce_class_weights_and_ignored_anchor():
    losses, p, outputs = _three_anchor_case("bce", class_weights=(1.0, 3.0), giou_weight=0.0)
    bce = lambda pr, y: -(y * math.log(pr) + (1 - y) * math.log(1 - pr))  # noqa: E731
    expected = (1.0 * bce(0.3, 0) + 3.0 * bce(0.6, 1)  # anchor 0 positive weed
                + 1.0 * bce(0.2, 0) + 3.0 * bce(0.4, 0))  # anchor 2 negative
    assert float(losses["cls"]) == pytest.approx(expected, rel=1e-5)
    losses["loss"].backward()
    assert torch.all(outputs["cls_logits"].grad[0, 1] == 0)  # ignored anchor gets no gradient
    assert torch.all(outputs["cls_logits"].grad[0, 0] != 0)


def test_dense_loss_without_boxes_is_finite_and_backpropagates():
    outputs = {"cls_logits": torch.zeros(1, 5, 2, requires_grad=True),
               "bbox_regression": torch.zeros(1, 5, 4, requires_grad=True),
               "anchors": torch.tensor([[0.0, 0, 10, 10]] * 5)}
    for kind in ("vfl", "focal", "bce"):
        losses = dense_detection_loss(outputs, [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64)}],
                                      BoxCoder(), Matcher(), DenseLossParams(cls_loss=kind))
        assert float(losses["num_pos"]) == 0
        assert torch.isfinite(losses["loss"])
        losses["loss"].backward()


def test_dense_loss_rejects_bad_labels():
    outputs = {"cls_logits": torch.zeros(1, 1, 2), "bbox_regression": torch.zeros(1, 1, 4),
               "anchors": torch.tensor([[0.0, 0, 10, 10]])}
    with pytest.raises(ValueError, match="labels"):
        dense_detection_loss(outputs, [{"boxes": torch.tensor([[0.0, 0, 10, 10]]), "labels": torch.tensor([0])}],
                             BoxCoder(), Matcher(), DenseLossParams())


def test_difficult_box_gets_no_positive_and_its_anchors_are_ignored():
    """A difficult box: the anchor that would be its positive (IoU 0.64) and the one between the thresholds
    get no gradient; the far anchor stays background; no box, no regression loss."""
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    anchors = torch.tensor([[0.0, 0.0, 8.0, 8.0], [0.0, 0.0, 10.0, 4.5], [50.0, 50.0, 60.0, 60.0]])
    outputs = {"cls_logits": torch.zeros(1, 3, 2, requires_grad=True),
               "bbox_regression": torch.zeros(1, 3, 4, requires_grad=True), "anchors": anchors}
    targets = [{"boxes": gt, "labels": torch.tensor([2]), "difficult": torch.tensor([True])}]
    losses = dense_detection_loss(outputs, targets, BoxCoder(), Matcher(), DenseLossParams(cls_loss="bce"))
    assert float(losses["num_pos"]) == 0.0 and float(losses["smooth_l1"]) == 0.0
    losses["loss"].backward()
    g = outputs["cls_logits"].grad[0]
    assert torch.all(g[0] == 0) and torch.all(g[1] == 0) and torch.all(g[2] > 0)
    # the same box, not difficult: anchor 0 is a positive again
    targets[0]["difficult"] = torch.tensor([False])
    again = dense_detection_loss(outputs, targets, BoxCoder(), Matcher(), DenseLossParams(cls_loss="bce"))
    assert float(again["num_pos"]) == 1.0


def test_difficult_box_does_not_take_another_boxes_positive():
    """Next to a difficult box, an ordinary box keeps its own positive anchor and label."""
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [40.0, 40.0, 60.0, 60.0]])
    anchors = torch.tensor([[0.0, 0.0, 10.0, 10.0], [40.0, 40.0, 60.0, 60.0], [100.0, 100.0, 110.0, 110.0]])
    outputs = {"cls_logits": torch.zeros(1, 3, 2, requires_grad=True),
               "bbox_regression": torch.zeros(1, 3, 4, requires_grad=True), "anchors": anchors}
    targets = [{"boxes": boxes, "labels": torch.tensor([1, 2]), "difficult": torch.tensor([True, False])}]
    losses = dense_detection_loss(outputs, targets, BoxCoder(), Matcher(), DenseLossParams(cls_loss="bce"))
    assert float(losses["num_pos"]) == 1.0
    losses["loss"].backward()
    g = outputs["cls_logits"].grad[0]
    assert torch.all(g[0] == 0)  # ignored (difficult rice)
    assert g[1, 1] < 0 and g[1, 0] > 0  # positive weed: push weed up, rice down


def test_small_difficult_box_best_anchor_is_ignored_not_background():
    """A sliver that no anchor covers at IoU 0.4: as an ordinary box its best anchor is a (low-quality)
    positive; as a difficult box that anchor must be ignored, not taught as background."""
    sliver = torch.tensor([[0.0, 0.0, 6.0, 30.0]])
    anchors = torch.tensor([[0.0, 0.0, 24.0, 24.0], [30.0, 0.0, 54.0, 24.0], [100.0, 100.0, 124.0, 124.0]])
    assert float(box_iou(sliver, anchors).max()) < 0.4
    outputs = {"cls_logits": torch.zeros(1, 3, 2, requires_grad=True),
               "bbox_regression": torch.zeros(1, 3, 4, requires_grad=True), "anchors": anchors}
    plain = dense_detection_loss(outputs, [{"boxes": sliver, "labels": torch.tensor([1])}], BoxCoder(), Matcher(),
                                 DenseLossParams(cls_loss="bce"))
    assert float(plain["num_pos"]) == 1.0
    hard = dense_detection_loss(outputs, [{"boxes": sliver, "labels": torch.tensor([1]),
                                           "difficult": torch.tensor([True])}], BoxCoder(), Matcher(),
                                DenseLossParams(cls_loss="bce"))
    hard["loss"].backward()
    g = outputs["cls_logits"].grad[0]
    assert torch.all(g[0] == 0)  # the sliver's best anchor: ignored
    assert torch.all(g[2] > 0)  # a far anchor: background
