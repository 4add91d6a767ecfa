"""``agrinav data fit``: do a dataset's boxes fit a detector's anchors at its input size?"""

from __future__ import annotations

import json

import numpy as np
import pytest

from agrinav.perception.anchor_fit import box_fit, fit_text, scaled_boxes
from agrinav.perception.data import DetectionDataset, Sample
from agrinav.perception.data.__main__ import main as data_main


def one_image(boxes, labels, w=96, h=96) -> DetectionDataset:
    return DetectionDataset([Sample("a", None, np.zeros((h, w, 3), np.uint8), w, h, np.asarray(boxes, np.float32),
                                    np.asarray(labels))], name="one")


def test_boxes_scale_as_the_data_layer_resizes_without_letterbox():
    ds = one_image([[10, 10, 20, 20]], [1], w=100, h=50)
    (b,), (lab,) = scaled_boxes(ds, 200)
    assert b.tolist() == [[20.0, 40.0, 40.0, 80.0]] and lab.tolist() == [1]
    (b,), _ = scaled_boxes(ds, (100, 400))  # (h, w)
    assert b.tolist() == [[40.0, 20.0, 80.0, 40.0]]


@pytest.fixture(scope="module")
def tiny(tiny_model):
    from agrinav.perception.detect import load_detector

    return load_detector(str(tiny_model)).model


def test_an_anchor_shaped_box_is_covered_and_a_speck_is_not(tiny):
    anchors = tiny.anchor_generator.for_image_size(96, 96)
    a = anchors[len(anchors) // 2].tolist()  # some anchor inside the frame's anchor grid
    r = box_fit(one_image([a, [40, 40, 42, 42]], [1, 2]), tiny, 96)
    assert r["boxes"] == 2 and r["covered"] == pytest.approx(0.5)
    assert r["per_class"]["rice"]["covered"] == 1.0 and r["per_class"]["weed"]["covered"] == 0.0
    assert r["best_iou"][0] == pytest.approx(1.0, abs=1e-5) and r["best_iou"][1] < 0.5
    assert sum(b["boxes"] for b in r["by_side"]) == 2 and r["threshold"] == 0.5
    assert r["per_class"]["weed"]["median_side_px"] == pytest.approx(2.0)
    # the speck is under half the smallest anchor: the advice says so
    assert "smaller than the smallest anchor" in fit_text("one", r)
    # at a 4x larger input the same speck is 8 px: closer to an anchor than at 96
    assert box_fit(one_image([[40, 40, 42, 42]], [2]), tiny, 384)["best_iou"][0] > r["best_iou"][1]


def test_fit_command_with_weights_and_with_a_recipe(tiny_model, tmp_path, capsys):
    out = tmp_path / "fit"
    assert data_main(["fit", "synthetic:5:4:96", "--model", str(tiny_model), "--out", str(out)]) == 0
    doc = json.loads((out / "fit.json").read_text())
    r = doc["sets"]["synthetic:5:4:96"]
    assert doc["model"] == str(tiny_model) and r["input_size"] == 96 and 0 <= r["covered"] <= 1
    assert "sides" not in r and (out / "fit.png").stat().st_size > 1000
    assert "have an anchor at IoU >= 0.5" in capsys.readouterr().out
    # a recipe's model, before any training: the spec's lightweight layout at its 192 px CPU input
    assert data_main(["fit", "synthetic:5:4:96", "--config", "train_lightweight"]) == 0
    printed = capsys.readouterr().out
    assert "at a 192 px input" in printed and "(anchors 28-112 px)" in printed
    # torchvision's RetinaNet has no anchor generator of ours: one clear error
    with pytest.raises(SystemExit) as e:
        data_main(["fit", "synthetic:5:2:96", "--config", "train_baseline"])
    assert e.value.code == 2 and "no anchor generator" in capsys.readouterr().err


def small_model(**over):
    from agrinav.perception.models import build_model

    kw = dict(input_size=96, channels=[8, 8, 16, 16, 32], convs_per_stage=1, separable=False, fpn_channels=16,
              head_channels=16, head_convs=1, head_norm="bn")
    kw.update(over)
    return build_model("lightweight_ds", **kw)


def _inside(anchors, w, h):
    a = anchors.numpy()
    return a[(a[:, 0] >= 0) & (a[:, 1] >= 0) & (a[:, 2] <= w) & (a[:, 3] <= h)]


def test_a_wide_input_is_fitted_as_wide():
    """A 64 x 128 (h x w) model: an anchor in the right half of its frame exists only if the anchors are
    laid out for h = 64, w = 128, not the other way round."""
    m = small_model(input_size=[64, 128])
    a = _inside(m.anchor_generator.for_image_size(64, 128), 128, 64)
    right = a[a[:, 0] > 80][0].tolist()
    r = box_fit(one_image([right], [1], w=128, h=64), m)
    assert r["input_size"] == [64, 128] and r["best_iou"][0] == pytest.approx(1.0, abs=1e-5)


def test_the_models_own_threshold_and_assigner_are_used():
    import torch

    from agrinav.perception.models.anchors import best_anchor_iou

    strict, plain = small_model(fg_iou_threshold=0.7), small_model()
    anchors = plain.anchor_generator.for_image_size(96, 96)
    # a box whose best anchor IoU lies between the two thresholds (both models share their anchors)
    for side in np.linspace(4, 60, 300):
        box = [40 - side / 2, 44 - side / 2, 40 + side / 2, 44 + side / 2]
        iou = float(best_anchor_iou(torch.tensor([box]), anchors)[0])
        if 0.52 < iou < 0.68:
            break
    else:
        pytest.fail("no box between the thresholds")
    assert box_fit(one_image([box], [1]), strict, 96)["covered"] == 0.0
    assert box_fit(one_image([box], [1]), plain, 96)["covered"] == 1.0
    r = box_fit(one_image([box], [1]), small_model(assigner="atss"), 96)
    assert r["assigner"] == "atss" and "assigns anchors by ATSS" in fit_text("x", r)


def test_difficult_boxes_are_counted_apart_and_the_advice_names_both_ends(tiny):
    ds = one_image([[10, 10, 12, 12], [20, 20, 22, 22], [0, 0, 96, 96], [30, 30, 70, 70]], [1, 2, 1, 2])
    ds.samples[0].difficult = np.array([True, False, False, False])
    r = box_fit(ds, tiny, 96)
    assert r["difficult"] == 1 and r["boxes"] == 4
    assert sum(b["difficult"] for b in r["by_side"]) == 1 and r["by_side"][0]["difficult"] == 1  # the 2-px speck
    assert r["covered_ordinary"] == pytest.approx(float(np.mean(np.asarray(r["best_iou"][1:]) >= 0.5)))
    text = fit_text("one", r)
    assert "without the 1 difficult boxes" in text
    smallest = min(min(lvl) for lvl in r["anchor_sizes"])
    largest = max(max(lvl) for lvl in r["anchor_sizes"])
    assert smallest > 2 and "smaller than the smallest anchor" in text  # the two specks
    assert "train and detect on tiles (tiles:GRID:SPEC" in text  # the other way to make small plants larger
    if largest < 96 / 1.2:  # the whole-frame box is far beyond the largest anchor of this tiny layout
        assert "larger than the largest anchor" in text


def test_onnx_model_takes_no_other_size(tiny_model, tmp_path):
    from agrinav.perception import cli

    onnx = tmp_path / "t.onnx"
    assert cli.main(["export", "--model", str(tiny_model), "--format", "onnx", "--out", str(onnx)]) == 0
    assert data_main(["fit", "synthetic:5:2:96", "--model", str(onnx)]) == 0
    with pytest.raises(SystemExit) as e:
        data_main(["fit", "synthetic:5:2:96", "--model", str(onnx), "--size", "128"])
    assert e.value.code == 2


def test_plants_beyond_the_largest_anchor_on_tiles_get_tile_advice(tiny):
    r = box_fit(one_image([[0, 0, 96, 96], [2, 2, 94, 94]], [1, 2]), tiny, 960)  # 900+ px at the input
    largest = max(max(lvl) for lvl in r["anchor_sizes"])
    assert largest < 900 and r["covered"] == 0.0
    assert "larger than the largest anchor" in fit_text("one", r) and "coarser grid" not in fit_text("one", r)
    assert "a coarser grid (larger tiles)" in fit_text("tiles:2x2:voc:/data/field", r)
