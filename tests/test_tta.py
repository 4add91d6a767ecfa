"""Flip test-time augmentation (``agrinav.perception.models.tta``, ``eval --tta`` / ``detect --tta``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agrinav.perception.models import build_model
from agrinav.perception.models.tta import FLIP_MODES, TTAError, flip_tta, tta_layout, unflip


def _tiny(**kw):
    torch.manual_seed(0)
    return build_model("lightweight_ds", input_size=96, channels=[8, 8, 16, 16, 32], convs_per_stage=1,
                       separable=False, fpn_channels=16, head_channels=16, head_convs=1, head_norm="bn", **kw).eval()


def _seeing(model, box=(20.0, 30.0, 44.0, 70.0)):
    """A stand-in network that sees one bright rectangle (``box`` in the unflipped image) wherever the
    input's flips put it: every anchor regresses that rectangle in the input it is given, the anchors
    overlapping it score high for a weed, the others low. A correct TTA gives back exactly the plain
    pass's outputs."""
    def run(images):
        h, w = images.shape[-2:]
        ys, xs = torch.nonzero(images[0, 0] > 0.5, as_tuple=True)
        seen = torch.tensor([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], dtype=torch.float32)
        anchors = model.anchor_generator.for_image_size(h, w)
        from torchvision.ops import box_iou

        iou = box_iou(anchors, seen)[:, 0]
        logits = torch.stack([torch.full_like(iou, -4.0), 8.0 * iou - 4.0], dim=1)  # rice low, weed by overlap
        deltas = model.box_coder.encode(seen.expand_as(anchors), anchors)
        return {"cls_logits": logits[None], "bbox_regression": deltas[None], "anchors": anchors,
                "image_size": (int(h), int(w))}

    image = torch.zeros(1, 3, 96, 96)
    x0, y0, x1, y1 = (int(v) for v in box)
    image[:, :, y0:y1, x0:x1] = 1.0
    return run, image


@pytest.mark.parametrize("mode", ["hflip", "flips"])
def test_flip_tta_maps_every_pass_back_onto_the_plain_anchors(mode):
    model = _tiny()
    run, image = _seeing(model)
    plain, tta = run(image), flip_tta(run, image, model, mode)
    assert torch.allclose(tta["bbox_regression"], plain["bbox_regression"], atol=1e-4)
    assert torch.allclose(torch.sigmoid(tta["cls_logits"]), torch.sigmoid(plain["cls_logits"]), atol=1e-4)
    boxes = model.box_coder.decode(tta["bbox_regression"][0], plain["anchors"])
    assert torch.allclose(boxes, torch.tensor([20.0, 30.0, 44.0, 70.0]).expand_as(boxes), atol=1e-3)
    # an unflipped pass without the mapping would put the weed score on the mirrored anchors
    mirrored = run(torch.flip(image, [3]))
    assert not torch.allclose(mirrored["cls_logits"], plain["cls_logits"], atol=1e-2)
    back, _ = unflip(mirrored, *tta_layout(model, 96, 96), hflip=True, vflip=False)
    assert torch.allclose(back, plain["cls_logits"], atol=1e-4)


def test_the_average_is_of_probabilities_and_none_is_the_plain_pass():
    model = _tiny()
    image = torch.rand(2, 3, 96, 96)
    with torch.no_grad():
        assert flip_tta(model, image, model, "none")["cls_logits"].equal(model(image)["cls_logits"])
        passes = [model(torch.flip(image, d) if d else image) for d in ([], [3], [2], [2, 3])]
        levels, a = tta_layout(model, 96, 96)
        probs = [torch.sigmoid(unflip(o, levels, a, h, v)[0]) for o, (h, v) in zip(passes, FLIP_MODES["flips"])]
        out = flip_tta(model, image, model, "flips")
    assert torch.allclose(torch.sigmoid(out["cls_logits"]), sum(probs) / 4, atol=1e-5)
    assert out["anchors"].equal(passes[0]["anchors"])


def test_layouts_that_a_flip_cannot_mirror_are_refused():
    model = _tiny()
    assert tta_layout(model, 96, 64) == ([(12, 8), (6, 4), (3, 2)], 9)
    with pytest.raises(TTAError, match="100 x 96 px does not divide by 8"):
        tta_layout(model, 96, 100)
    with pytest.raises(TTAError, match="center_offset 0.5"):
        tta_layout(_off(_tiny()), 96, 96)
    with pytest.raises(TTAError, match="dense detectors"):
        tta_layout(torch.nn.Identity(), 96, 96)
    with pytest.raises(TTAError, match="must be one of"):
        flip_tta(model, torch.zeros(1, 3, 96, 96), model, "rot90")


def _off(model):
    model.anchor_generator.params.center_offset = 0.0
    return model


def test_cli_choices_are_the_modes():
    from agrinav.perception.cli import TTA_CHOICES

    assert set(TTA_CHOICES) == set(FLIP_MODES)


def test_eval_and_detect_with_tta(tmp_path, confident_model, capsys):
    from PIL import Image

    from agrinav.cli import main
    from agrinav.perception.data import ReadParams, open_dataset
    from agrinav.perception.detect import DetectError, load_detector

    out = tmp_path / "ev"
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tta", "flips", "-q", "--draw", "0"]) == 0
    assert json.loads((out / "metrics.json").read_text())["tta"] == "flips"
    assert "tta flips" in capsys.readouterr().out
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tta", "hflip", "--tiles", "2x2", "-q", "--draw", "0"]) == 0  # every tile's pass flipped too
    m = json.loads((out / "metrics.json").read_text())
    assert m["tta"] == "hflip" and m["tiles"]["grid"] == "2x2"
    capsys.readouterr()
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tta", "flips", "--outcomes", "spray", "-q"]) == 2
    assert "runs one pass a frame" in capsys.readouterr().err
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tta", "hflip", "--size", "100", "-q"]) == 2
    assert "does not divide by" in capsys.readouterr().err
    img = tmp_path / "f.png"
    Image.fromarray(open_dataset("synthetic:2:1:128").load_image(0)).save(img)
    assert main(["detect", str(img), "--model", str(confident_model), "--out", str(tmp_path / "det"),
                 "--tta", "hflip", "--voc", "-q"]) == 0
    assert json.loads((tmp_path / "det" / "f.json").read_text())["tta"] == "hflip"
    pre = open_dataset(f"voc:{tmp_path / 'det' / 'voc'}", params=ReadParams(keep_empty=True))
    assert pre.samples[0].meta["source"].endswith("--tta hflip")
    # predict runs the averaged passes: its boxes are not one plain pass's
    plain, tta = load_detector(confident_model), load_detector(confident_model, tta="hflip")
    frame = open_dataset("synthetic:2:1:128").load_image(0)
    a, b = plain.predict(frame, score_threshold=0.3), tta.predict(frame, score_threshold=0.3)
    assert not (a["boxes"].shape == b["boxes"].shape and np.allclose(a["boxes"], b["boxes"], atol=1e-2))
    with pytest.raises(DetectError, match="must be one of"):
        load_detector(confident_model, tta="rot90")


def test_tta_through_onnxruntime_matches_pytorch(tmp_path, confident_model):
    from agrinav.perception.detect import load_detector
    from agrinav.perception.export import export_onnx

    det = load_detector(confident_model)
    export_onnx(det.model, tmp_path / "m.onnx", 96, det.meta)
    x = torch.rand(1, 3, 96, 96)
    torch_out = load_detector(confident_model, tta="flips").raw_outputs(x)
    onnx_out = load_detector(tmp_path / "m.onnx", tta="flips").raw_outputs(x)
    assert torch.allclose(torch_out["cls_logits"], onnx_out["cls_logits"], atol=1e-3)
    assert torch.allclose(torch_out["bbox_regression"], onnx_out["bbox_regression"], atol=1e-3)
