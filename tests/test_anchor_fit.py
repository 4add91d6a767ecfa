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
    assert "under half the smallest anchor" in fit_text("one", r)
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
