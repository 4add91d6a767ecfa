"""Anchor generator, matcher and box coder (agrinav.perception.models)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchvision.ops import box_iou

from agrinav.config import ConfigError
from agrinav.perception.models.anchors import AnchorGenerator, AnchorParams, anchor_coverage, cell_anchors
from agrinav.perception.models.box_coder import BoxCoder, BoxCoderParams
from agrinav.perception.models.heads import _flatten
from agrinav.perception.models.matcher import BELOW_LOW_THRESHOLD, BETWEEN_THRESHOLDS, Matcher, MatcherParams


def test_cell_anchors_area_and_ratio():
    a = cell_anchors([28.0, 56.0], [0.5, 1.0, 2.0])
    assert a.shape == (6, 4)
    w = a[:, 2] - a[:, 0]
    h = a[:, 3] - a[:, 1]
    # ratio-major order: index = ratio_index * n_sizes + size_index
    torch.testing.assert_close(w * h, torch.tensor([28.0, 56.0] * 3) ** 2)
    torch.testing.assert_close(h / w, torch.tensor([0.5, 0.5, 1.0, 1.0, 2.0, 2.0]))
    torch.testing.assert_close(a[:, :2] + a[:, 2:], torch.zeros(6, 2))  # centred on the origin


def test_generator_counts_and_positions():
    gen = AnchorGenerator(AnchorParams(strides=(8, 16, 32), sizes=((28, 56, 112),) * 3))
    sizes = [(4, 5), (2, 3), (1, 2)]
    anchors = gen(sizes)
    A = 9
    assert gen.num_anchors_per_location == A
    assert anchors.shape == (A * (20 + 6 + 2), 4)
    # level 1, cell (y=1, x=2), anchor a=4 (ratio 1:1, size 56)
    y, x, a = 1, 2, 4
    idx = A * 20 + (y * 3 + x) * A + a
    box = anchors[idx]
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    assert float(cx) == pytest.approx((x + 0.5) * 16)
    assert float(cy) == pytest.approx((y + 0.5) * 16)
    assert float(box[2] - box[0]) == pytest.approx(56.0)
    assert float(box[3] - box[1]) == pytest.approx(56.0)
    # first anchor of the first level: cell (0, 0), ratio 0.5, size 28
    first = anchors[0]
    assert float((first[0] + first[2]) / 2) == pytest.approx(4.0)
    assert float(first[3] - first[1]) == pytest.approx(28 * math.sqrt(0.5))


def test_octave_sizes_weeddet_base_scale_6():
    p = AnchorParams(base_scale=6.0)
    sizes = p.level_sizes()
    assert sizes[0] == pytest.approx((48.0, 48.0 * 2 ** (1 / 3), 48.0 * 2 ** (2 / 3)))
    assert sizes[2][0] == pytest.approx(6 * 32)


def test_anchor_params_validation():
    with pytest.raises(ConfigError) as e:
        AnchorGenerator(AnchorParams(sizes=((28, 56),) * 2))
    assert e.value.key == "sizes"
    with pytest.raises(ConfigError):
        AnchorGenerator(AnchorParams(ratios=(0.0, 1.0)))


def test_head_flatten_order_matches_anchor_order():
    """Head output [B, A*K, H, W] flattened must enumerate (y, x, a) like the anchor generator."""
    A, K, H, W = 3, 2, 2, 3
    x = torch.zeros(1, A * K, H, W)
    for a in range(A):
        for k in range(K):
            for yy in range(H):
                for xx in range(W):
                    x[0, a * K + k, yy, xx] = 1000 * yy + 100 * xx + 10 * a + k
    flat = _flatten(x, K)
    assert flat.shape == (1, H * W * A, K)
    for yy in range(H):
        for xx in range(W):
            for a in range(A):
                n = (yy * W + xx) * A + a
                assert flat[0, n].tolist() == [1000 * yy + 100 * xx + 10 * a + k for k in range(K)]


def _iou_anchor(iou: float) -> list[float]:
    # against gt [0, 0, 10, 10]: a box [0, 0, 10, 10*iou] inside it has IoU = iou
    return [0.0, 0.0, 10.0, 10.0 * iou]


def test_matcher_thresholds():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    anchors = torch.tensor([_iou_anchor(0.6), _iou_anchor(0.45), _iou_anchor(0.3), [50, 50, 60, 60]])
    iou = box_iou(gt, anchors)
    torch.testing.assert_close(iou[0, :3], torch.tensor([0.6, 0.45, 0.3]))
    m = Matcher(MatcherParams())(iou)
    assert m.tolist() == [0, BETWEEN_THRESHOLDS, BELOW_LOW_THRESHOLD, BELOW_LOW_THRESHOLD]


def test_matcher_low_quality_matches():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0], [100.0, 100.0, 110.0, 110.0]])
    anchors = torch.tensor([_iou_anchor(0.3), _iou_anchor(0.2), [200.0, 200, 210, 210]])
    iou = box_iou(gt, anchors)
    with_lq = Matcher(MatcherParams(allow_low_quality_matches=True))(iou)
    without = Matcher(MatcherParams(allow_low_quality_matches=False))(iou)
    assert without.tolist() == [-1, -1, -1]
    # the 0.3 anchor is gt 0's best -> positive; gt 1 overlaps nothing -> does not turn anchors positive
    assert with_lq.tolist() == [0, -1, -1]


def test_matcher_picks_best_gt_and_handles_empty():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 6.0]])
    anchors = torch.tensor([[0.0, 0.0, 10.0, 6.0]])
    assert Matcher()(box_iou(gt, anchors)).tolist() == [1]
    assert Matcher()(torch.zeros(0, 5)).tolist() == [-1] * 5


box_st = st.tuples(st.floats(-100, 500), st.floats(-100, 500), st.floats(1.0, 300), st.floats(1.0, 300))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(box_st, box_st), min_size=1, max_size=8),
       st.sampled_from([(1.0, 1.0, 1.0, 1.0), (10.0, 10.0, 5.0, 5.0)]))
def test_box_coder_round_trip(pairs, weights):
    boxes = torch.tensor([[x, y, x + w, y + h] for (x, y, w, h), _ in pairs], dtype=torch.float64)
    anchors = torch.tensor([[x, y, x + w, y + h] for _, (x, y, w, h) in pairs], dtype=torch.float64)
    coder = BoxCoder(BoxCoderParams(weights=weights, clip=math.log(1e6)))
    deltas = coder.encode(boxes, anchors)
    torch.testing.assert_close(coder.decode(deltas, anchors), boxes, atol=1e-6, rtol=1e-9)


def test_box_coder_zero_delta_is_anchor_and_clip():
    coder = BoxCoder()
    anchors = torch.tensor([[10.0, 20.0, 50.0, 40.0]])
    torch.testing.assert_close(coder.decode(torch.zeros(1, 4), anchors), anchors)
    huge = coder.decode(torch.tensor([[0.0, 0.0, 100.0, 100.0]]), anchors)
    assert torch.isfinite(huge).all()
    assert float(huge[0, 2] - huge[0, 0]) == pytest.approx(40.0 * 1000 / 16, rel=1e-4)


def test_anchor_coverage_counts():
    anchors = torch.tensor([[0.0, 0.0, 28.0, 28.0]])
    cov = anchor_coverage([torch.tensor([[0.0, 0.0, 28.0, 28.0], [0.0, 0.0, 8.0, 8.0]])], anchors,
                          labels=[torch.tensor([1, 2])])
    assert cov["n"] == 2
    assert cov["covered"] == pytest.approx(0.5)
    assert cov["by_label"] == {1: 1.0, 2: 0.0}
    assert cov["uncovered_outside_1to2"] == 0.0  # the uncovered box is square, just small
