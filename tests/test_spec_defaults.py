"""The spec's numbers as the models build them: anchors, assignment, losses and post-processing.

The shape and parameter-count tests catch a changed layer but not a changed anchor, loss weight,
threshold or NMS overlap; these read the values off the built models (not off the dataclasses
alone), so a preset that overrides a spec default fails here.
"""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from agrinav.perception.models import build_model  # noqa: E402
from agrinav.perception.models.box_coder import BoxCoder  # noqa: E402
from agrinav.perception.models.postprocess import DEFAULT_SCORE_THRESHOLDS, postprocess_detections  # noqa: E402


def level_sizes(model) -> list[list[float]]:
    return [list(s) for s in model.anchor_generator.params.level_sizes()]


def test_weeddet_anchors_assignment_and_loss_are_the_spec():
    m = build_model("weeddet")
    p = m.params
    octaves = [1.0, 2 ** (1 / 3), 2 ** (2 / 3)]
    # base scale 6 x stride x 2^(k/3), strides 8 / 16 / 32 (P3-P5), ratios 1:2, 1:1, 2:1: 9 per location
    for stride, sizes in zip((8, 16, 32), level_sizes(m)):
        assert sizes == pytest.approx([6.0 * stride * o for o in octaves])
    assert sorted(m.anchor_generator.params.ratios) == [0.5, 1.0, 2.0]
    assert m.anchor_generator.params.num_anchors_per_location == 9
    mp = p.matcher_params()
    assert (mp.high_threshold, mp.low_threshold) == (0.5, 0.4)
    lp = p.loss_params()
    assert (lp.cls_loss, lp.vfl_alpha, lp.vfl_gamma) == ("vfl", 0.75, 2.0)
    assert lp.smooth_l1_weight > 0 and lp.giou_weight > 0  # SmoothL1 + GIoU on regression


def test_lightweight_anchors_and_class_weights_are_the_spec():
    m = build_model("lightweight")
    for sizes in level_sizes(m):
        assert sizes == pytest.approx([28.0, 56.0, 112.0])
    assert sorted(m.anchor_generator.params.ratios) == [0.5, 1.0, 2.0]
    lp = m.params.loss_params()
    # class-weighted BCE, rice 1.0 / weed 3.0 (columns: label 1 = rice, label 2 = weed), + SmoothL1 only
    assert (lp.cls_loss, tuple(lp.class_weights)) == ("bce", (1.0, 3.0))
    assert lp.smooth_l1_weight > 0 and lp.giou_weight == 0.0


@pytest.mark.parametrize("name", ["weeddet", "lightweight"])
def test_deployment_thresholds_are_the_spec(name):
    # four separate candidates: rice just under / over tau_rice 0.25, weed just under / over tau_weed 0.15;
    # a model's own postprocess with no thresholds given keeps the two above
    assert DEFAULT_SCORE_THRESHOLDS == {1: 0.25, 2: 0.15}
    anchors = torch.tensor([[0.0, 0, 10, 10], [20.0, 0, 30, 10], [40.0, 0, 50, 10], [60.0, 0, 70, 10]])
    logits = torch.full((1, 4, 2), -20.0)
    logits[0, 0, 0], logits[0, 1, 0] = _logit(0.24), _logit(0.26)
    logits[0, 2, 1], logits[0, 3, 1] = _logit(0.14), _logit(0.16)
    outputs = {"cls_logits": logits, "bbox_regression": torch.zeros(1, 4, 4), "anchors": anchors,
               "image_size": (16, 80)}
    d = build_model(name).postprocess(outputs)[0]
    assert sorted(zip(d["labels"].tolist(), d["scores"].tolist())) == [(1, pytest.approx(0.26)),
                                                                      (2, pytest.approx(0.16))]


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


@pytest.mark.parametrize("name", ["weeddet", "lightweight"])
def test_nms_suppresses_at_iou_045(name):
    # three weed candidates of one class: B overlaps A at IoU 0.5 (> 0.45: suppressed), C overlaps A at
    # IoU 0.4 (< 0.45: kept). A model's own postprocess must use the spec's NMS overlap.
    a = [0.0, 0.0, 30.0, 30.0]
    b = [0.0, 0.0, 30.0, 15.0]  # inside a: IoU 450 / 900 = 0.5
    c = [0.0, 0.0, 30.0, 12.0]  # inside a: IoU 360 / 900 = 0.4
    anchors = torch.tensor([a, b, c])
    logits = torch.full((1, 3, 2), -20.0)
    logits[0, :, 1] = torch.tensor([_logit(0.9), _logit(0.8), _logit(0.7)])
    outputs = {"cls_logits": logits, "bbox_regression": torch.zeros(1, 3, 4), "anchors": anchors,
               "image_size": (64, 64)}
    d = build_model(name).postprocess(outputs)[0]
    assert d["scores"].tolist() == pytest.approx([0.9, 0.7])
    # and the bare function's default is the same overlap
    d = postprocess_detections(logits, torch.zeros(1, 3, 4), anchors, (64, 64), BoxCoder())[0]
    assert d["scores"].tolist() == pytest.approx([0.9, 0.7])
