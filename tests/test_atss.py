"""ATSS anchor assignment (agrinav.perception.models.matcher.AtssMatcher) on constructed anchors."""

import pytest
import torch
from torchvision.ops import box_iou

from agrinav.config import ConfigError
from agrinav.perception.models import build_model
from agrinav.perception.models.anchors import AnchorGenerator, AnchorParams
from agrinav.perception.models.box_coder import BoxCoder
from agrinav.perception.models.losses import DenseLossParams, dense_detection_loss
from agrinav.perception.models.matcher import (BELOW_LOW_THRESHOLD, AtssMatcher, Matcher, MatcherParams,
                                               make_matcher, match_anchors)


def atss(topk: int, a: int = 1) -> AtssMatcher:
    return AtssMatcher(MatcherParams(assigner="atss", atss_topk=topk), anchors_per_location=a)


def test_threshold_is_mean_plus_std_of_the_candidates():
    # gt [0,0,10,10]; boxes [0,0,10,h] inside it have IoU h/10 and centre (5, h/2), inside the box
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    hs = [8.0, 7.5, 1.0, 1.0, 1.0, 1.0]
    anchors = torch.tensor([[0.0, 0.0, 10.0, h] for h in hs] + [[100.0, 100.0, 110.0, 110.0]])
    # candidates: the 6 nearest (the far one is left out); IoUs 0.8, 0.75, 0.1 x 4:
    # mean 0.325, unbiased std 0.349 -> threshold 0.674: the 0.8 and 0.75 anchors are positive
    ious = torch.tensor([h / 10.0 for h in hs])
    assert abs(float(ious.mean() + ious.std()) - 0.674) < 1e-3
    assert atss(6).match(gt, anchors).tolist() == [0, 0, -1, -1, -1, -1, -1]


def test_anchor_centre_must_lie_inside_the_box():
    gt = torch.tensor([[0.0, 0.0, 4.0, 4.0]])

    def at(cx, cy):  # an 8 x 8 anchor centred at (cx, cy)
        return [cx - 4.0, cy - 4.0, cx + 4.0, cy + 4.0]

    anchors = torch.tensor([at(2, 2), at(5, 2)] + [at(2, -6), at(2, 10), at(-6, 2), at(10, 2), at(-6, -6),
                                                     at(10, 10), at(100, 100)])
    iou = box_iou(gt, anchors)[0]
    torch.testing.assert_close(iou[:2], torch.tensor([0.25, 12.0 / 68.0]))
    assert torch.all(iou[2:] == 0)
    # candidates: the 8 nearest; threshold 0.154 < both IoUs, but anchor 1's centre (5, 2) is outside
    cand = iou[:8]
    assert float(cand.mean() + cand.std()) < float(iou[1])
    assert atss(8).match(gt, anchors).tolist() == [0] + [BELOW_LOW_THRESHOLD] * 8


def test_an_anchor_claimed_by_two_boxes_goes_to_the_one_it_overlaps_most():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0], [2.0, 0.0, 12.0, 10.0]])
    anchors = torch.tensor([[0.5, 0.0, 10.5, 10.0], [200.0, 0.0, 210.0, 10.0]])
    iou = box_iou(gt, anchors)[:, 0]
    assert iou[0] > iou[1]
    # one candidate each (topk 1): no spread, so the threshold is its own IoU; both claim anchor 0
    assert atss(1).match(gt, anchors).tolist() == [0, -1]
    assert atss(1).match(gt.flip(0), anchors).tolist() == [1, -1]


def test_candidates_are_taken_on_every_level():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    level0 = [[0.0, 0.0, 10.0, 10.0], [20.0, 0.0, 30.0, 10.0], [40.0, 0.0, 50.0, 10.0]]
    level1 = [[-10.0, -10.0, 20.0, 20.0], [100.0, 100.0, 130.0, 130.0]]
    anchors = torch.tensor(level0 + level1)
    # one level: the single nearest anchor is the only candidate -> positive
    assert atss(1).match(gt, anchors).tolist() == [0, -1, -1, -1, -1]
    # two levels: one candidate on each (IoU 1 and 0.11); mean + std of two values exceeds both
    assert atss(1).match(gt, anchors, [3, 2]).tolist() == [-1] * 5
    with pytest.raises(ValueError, match="sums to 4"):
        atss(1).match(gt, anchors, [3, 1])


def test_topk_counts_anchor_positions_not_anchors():
    # A = 9 anchors per location (3 sizes x 3 ratios): topk 1 takes the 9 anchors of the nearest cell
    gen = AnchorGenerator(AnchorParams(strides=(8,), base_scale=3.0))
    anchors = gen([(8, 8)])
    gt = torch.tensor([[16.0, 16.0, 40.0, 40.0]])  # centred on the cell (28, 28); the 24-px square fits
    m = atss(1, a=9).match(gt, anchors)
    ctr = (anchors[m >= 0, :2] + anchors[m >= 0, 2:]) / 2
    assert int((m >= 0).sum()) >= 1
    torch.testing.assert_close(ctr, torch.full_like(ctr, 28.0))
    best = int(box_iou(gt, anchors)[0].argmax())
    assert int(m[best]) == 0
    # counted as anchors (a = 1), topk 1 is a single candidate: positive alone (no spread)
    assert int((atss(1, a=1).match(gt, anchors) >= 0).sum()) == 1


def test_small_plant_gets_more_positives_than_the_low_quality_rule():
    gen = AnchorGenerator(AnchorParams(strides=(8, 16, 32), base_scale=3.0))
    sizes = [(64, 64), (32, 32), (16, 16)]
    anchors = gen(sizes)
    per_level = [h * w * gen.num_anchors_per_location for h, w in sizes]
    gt = torch.tensor([[101.0, 97.0, 113.0, 109.0]])  # 12 x 12 px: best anchor IoU well under 0.4
    assert float(box_iou(gt, anchors).max()) < 0.4
    iou_pos = match_anchors(gt, anchors, Matcher()) >= 0
    atss_pos = match_anchors(gt, anchors, atss(9, a=gen.num_anchors_per_location), per_level) >= 0
    iou = box_iou(gt, anchors)[0]
    assert int(iou_pos.sum()) == int((iou == iou.max()).sum()) == 2  # only the low-quality rule's best (tied)
    assert int(atss_pos.sum()) > 2 * int(iou_pos.sum())
    ctr = (anchors[atss_pos, :2] + anchors[atss_pos, 2:]) / 2
    assert torch.all((ctr > gt[0, :2]) & (ctr < gt[0, 2:]))
    assert torch.all(torch.nonzero(atss_pos).squeeze(1) < per_level[0])  # all on P3


def test_empty_ground_truth_is_all_background():
    anchors = torch.tensor([[0.0, 0.0, 10.0, 10.0]] * 3)
    assert atss(9).match(torch.zeros(0, 4), anchors).tolist() == [-1, -1, -1]


def test_difficult_box_positives_are_ignored_under_atss():
    gt = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    anchors = torch.tensor([[0.0, 0.0, 10.0, 8.0], [100.0, 100.0, 110.0, 110.0]])
    outputs = {"cls_logits": torch.zeros(1, 2, 2, requires_grad=True),
               "bbox_regression": torch.zeros(1, 2, 4, requires_grad=True), "anchors": anchors}
    plain = dense_detection_loss(outputs, [{"boxes": gt, "labels": torch.tensor([2])}], BoxCoder(), atss(1),
                                 DenseLossParams(cls_loss="bce"))
    assert float(plain["num_pos"]) == 1.0
    hard = dense_detection_loss(outputs, [{"boxes": gt, "labels": torch.tensor([2]),
                                           "difficult": torch.tensor([True])}], BoxCoder(), atss(1),
                                DenseLossParams(cls_loss="bce"))
    hard["loss"].backward()
    g = outputs["cls_logits"].grad[0]
    assert float(hard["num_pos"]) == 0.0
    assert torch.all(g[0] == 0)  # the box's ATSS positive: ignored, not background
    assert torch.all(g[1] > 0)  # the far anchor: background


def test_make_matcher_and_validation():
    assert isinstance(make_matcher(MatcherParams()), Matcher)
    assert isinstance(make_matcher(MatcherParams(assigner="atss"), 9), AtssMatcher)
    with pytest.raises(ConfigError, match="assigner"):
        MatcherParams(assigner="atts").validate()
    with pytest.raises(ConfigError, match="atss_topk"):
        MatcherParams(assigner="atss", atss_topk=0).validate()


def test_detector_trains_with_atss():
    model = build_model("lightweight_ds", assigner="atss", input_size=128)
    assert isinstance(model.matcher, AtssMatcher)
    assert model.matcher.anchors_per_location == 9
    out = model(torch.zeros(1, 3, 128, 128))
    assert sum(out["anchors_per_level"]) == out["anchors"].shape[0]
    tgt = [{"boxes": torch.tensor([[30.0, 30.0, 44.0, 46.0]]), "labels": torch.tensor([2])}]
    losses = model.loss(out, tgt)
    assert float(losses["num_pos"]) >= 1 and torch.isfinite(losses["loss"])
    losses["loss"].backward()
    with pytest.raises(ConfigError, match="assigner"):
        build_model("lightweight_ds", assigner="nearest")
    assert model.config["assigner"] == "atss"
    assert build_model("lightweight_ds").config["assigner"] == "iou"


def test_assignment_table_counts_every_box_once_per_assigner():
    from agrinav.perception.data import open_dataset
    from agrinav.perception.models.benchmark import assignment_table

    rows = assignment_table("synthetic:0:3", size=256)
    n = sum(len(s.boxes) for s in open_dataset("synthetic:0:3").samples)
    for name in ("iou", "atss"):
        mine = [r for r in rows if r["assigner"] == name]
        assert sum(r["boxes"] for r in mine) == n
        assert all(r["positives_per_box"] >= 0 and 0 <= r["without_positive"] <= r["boxes"] for r in mine)
        edges = [r["side_px"] for r in mine]
        assert edges == sorted(edges, key=lambda e: e[0])
    total = {name: sum(r["positives_per_box"] * r["boxes"] for r in rows if r["assigner"] == name)
             for name in ("iou", "atss")}
    assert total["atss"] > total["iou"]  # 9 candidate positions per level: more, looser positives
