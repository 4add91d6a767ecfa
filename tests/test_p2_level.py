"""A finer pyramid level (P2, stride 4) grown onto a three-level lightweight detector."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from agrinav.config import ConfigError  # noqa: E402
from agrinav.perception.models import build_model  # noqa: E402
from agrinav.perception.models.backbones import LightweightBackbone  # noqa: E402
from agrinav.perception.models.fpn import FPN  # noqa: E402

SMALL = dict(input_size=64, channels=[8, 8, 16, 16, 32], convs_per_stage=1, separable=False, fpn_channels=16,
             head_channels=16, head_convs=1, head_norm="bn")


def test_backbone_from_stage_2_returns_the_stride_4_map_first():
    bb = LightweightBackbone((8, 12, 16, 24, 32), 1, from_stage=2).eval()
    feats = bb(torch.zeros(1, 3, 64, 64))
    assert bb.strides == (4, 8, 16, 32)
    assert bb.out_channels == (12, 16, 24, 32)
    assert [tuple(f.shape[1:]) for f in feats] == [(12, 16, 16), (16, 8, 8), (24, 4, 4), (32, 2, 2)]
    assert LightweightBackbone((8, 12, 16, 24, 32), 1).strides == (8, 16, 32)
    with pytest.raises(ValueError, match="from_stage"):
        LightweightBackbone((8, 12, 16, 24, 32), 1, from_stage=1)


def test_finer_level_leaves_the_coarser_levels_keys_and_outputs_alone():
    torch.manual_seed(0)
    fpn3 = FPN([16, 24, 32], 8).eval()
    fpn4 = FPN([16, 24, 32], 8, fine_in_channels=(12,)).eval()
    missing, unexpected = fpn4.load_state_dict(fpn3.state_dict(), strict=False)
    assert unexpected == []
    assert missing and all(k.startswith(("fine_lateral.", "fine_output.")) for k in missing)
    c2, c3, c4, c5 = (torch.randn(1, c, s, s) for c, s in ((12, 16), (16, 8), (24, 4), (32, 2)))
    p3_p5 = fpn3([c3, c4, c5])
    p2_p5 = fpn4([c2, c3, c4, c5])
    assert tuple(p2_p5[0].shape) == (1, 8, 16, 16)
    for a, b in zip(p3_p5, p2_p5[1:]):  # the top-down path runs coarse -> fine: P3-P5 are unchanged
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="takes 4 feature maps, got 3"):
        fpn4([c3, c4, c5])


def test_p2_detector_has_stride_4_anchors_and_grows_from_a_trained_model():
    torch.manual_seed(0)
    base = build_model("lightweight_ds", **SMALL).eval()
    grown = build_model("lightweight_ds", **SMALL, p2_level=True).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert unexpected == [] and all(k.startswith("fpn.fine_") for k in missing)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        out3, out4 = base(x), grown(x)
    a = grown.anchor_generator.num_anchors_per_location
    assert out4["anchors_per_level"] == [16 * 16 * a] + out3["anchors_per_level"]
    n2 = out4["anchors_per_level"][0]
    # the new level's anchors: stride 4, base_scale 3 -> 12, 15.1, 19.0 px (square ones)
    p2 = out4["anchors"][:n2]
    sides = ((p2[:, 2] - p2[:, 0]) * (p2[:, 3] - p2[:, 1])).sqrt()
    torch.testing.assert_close(sides.min(), torch.tensor(12.0))
    assert float(sides.max()) == pytest.approx(3 * 4 * 2 ** (2 / 3), rel=1e-4)
    torch.testing.assert_close(out4["anchors"][n2:], out3["anchors"])
    # the shared head reads P3-P5 as before: their outputs are the trained model's, bit for bit
    torch.testing.assert_close(out4["cls_logits"][:, n2:], out3["cls_logits"])
    torch.testing.assert_close(out4["bbox_regression"][:, n2:], out3["bbox_regression"])
    assert out4["cls_logits"].shape[1] == sum(out4["anchors_per_level"])


def test_p2_detector_trains_and_predicts_small_boxes():
    torch.manual_seed(0)
    m = build_model("lightweight_ds", **SMALL, p2_level=True)
    targets = [{"boxes": torch.tensor([[10.0, 10.0, 22.0, 22.0]]), "labels": torch.tensor([2])}]
    out = m(torch.randn(1, 3, 64, 64))
    losses = m.loss(out, targets)
    assert torch.isfinite(losses["loss"]) and losses["num_pos"] > 0
    losses["loss"].backward()
    assert m.fpn.fine_lateral[0][0].weight.grad.abs().sum() > 0
    dets = m.predict(torch.randn(1, 3, 64, 64), score_thresholds=0.0)
    assert dets[0]["boxes"].shape[1] == 4


def test_per_level_anchor_sizes_must_cover_the_p2_level():
    with pytest.raises(ConfigError, match="anchor_sizes"):
        build_model("lightweight", input_size=64, p2_level=True)  # the spec's sizes list three levels
    m = build_model("lightweight_ds", **SMALL, p2_level=True, anchor_sizes=[[8, 12], [16, 24], [32, 48], [64, 96]])
    assert len(m.anchor_generator.params.level_sizes()) == 4


def test_p2_detector_exports_to_onnx_with_its_four_levels_of_anchors(tmp_path):
    pytest.importorskip("onnxruntime")
    import numpy as np

    from agrinav.perception.export import anchors_path, check_onnx, export_onnx

    torch.manual_seed(0)
    m = build_model("lightweight_ds", **SMALL, p2_level=True).eval()
    path = tmp_path / "p2.onnx"
    export_onnx(m, path, 64, {"input_size": 64})
    with torch.no_grad():
        ref = m(torch.zeros(1, 3, 64, 64))
    anchors = np.load(anchors_path(path))
    assert anchors.shape[0] == sum(ref["anchors_per_level"]) == (16 * 16 + 8 * 8 + 4 * 4 + 2 * 2) * 9
    assert np.allclose(anchors, ref["anchors"].numpy())
    assert check_onnx(m, path, 64, tolerance=1e-3)["max_abs_diff"] < 1e-4
