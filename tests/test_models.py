"""Detector models: shapes, parameter counts, config rebuild, checkpoints, post-processing, overfit."""

import math

import pytest
import torch
from torchvision.ops import box_iou

from agrinav.config import ConfigError
from agrinav.perception import models
from agrinav.perception.models import build_model, load_model, save_model
from agrinav.perception.models.box_coder import BoxCoder
from agrinav.perception.models.postprocess import postprocess_detections



@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: robust timing when other processes load the 2-core machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)

# measured with agrinav.perception.models.parameter_table() (2 class columns)
EXPECTED_PARAMS = {"weeddet": 26_429_254, "lightweight": 10_381_078, "lightweight_ds": 1_674_454,
                   "retinanet": 32_221_814}


@pytest.fixture(scope="module")
def built():
    torch.manual_seed(0)
    return {name: build_model(name).eval() for name in models.MODEL_NAMES}


def _expected_anchors(name: str, size: int) -> int:
    if name == "retinanet":  # P3-P7, torchvision's stride-2 convs: ceil halvings
        n, s = 0, math.ceil(size / 8)
        for _ in range(5):
            n += s * s
            s = math.ceil(s / 2)
        return 9 * n
    return 9 * sum(math.ceil(size / s) ** 2 for s in (8, 16, 32))


@pytest.mark.parametrize("size", [192, 256])
@pytest.mark.parametrize("name", models.MODEL_NAMES)
def test_output_shapes(built, name, size):
    m = built[name]
    with torch.no_grad():
        out = m(torch.randn(2, 3, size, size))
    n = _expected_anchors(name, size)
    assert out["cls_logits"].shape == (2, n, 2)
    assert out["bbox_regression"].shape == (2, n, 4)
    assert out["anchors"].shape == (n, 4)
    assert tuple(out["image_size"]) == (size, size)
    dets = m.postprocess(out)
    assert len(dets) == 2
    for d in dets:
        assert d["boxes"].shape[1] == 4 and d["labels"].dtype == torch.int64
        assert set(d["labels"].tolist()) <= {1, 2}
        assert d["scores"].numel() == 0 or (0 <= float(d["scores"].min()) and float(d["scores"].max()) <= 1)


def test_parameter_counts(built):
    for name, expected in EXPECTED_PARAMS.items():
        assert sum(p.numel() for p in built[name].parameters()) == expected, name
    # the spec's "1.68 M" is met only by the separable layout
    assert abs(EXPECTED_PARAMS["lightweight_ds"] - 1.68e6) <= 0.05 * 1.68e6
    assert EXPECTED_PARAMS["lightweight"] > 3 * 1.68e6
    # even one 3x3 conv per stage is far above 1.68 M
    assert sum(p.numel() for p in build_model("lightweight", convs_per_stage=1).parameters()) == 7_236_438
    table = models.parameter_table(("lightweight_ds",))
    assert table[0]["total"] == EXPECTED_PARAMS["lightweight_ds"]
    assert table[0]["backbone"] + table[0]["fpn"] + table[0]["head"] == table[0]["total"]


def test_config_rebuilds_same_model(built):
    for name in ("weeddet", "lightweight_ds", "retinanet"):
        m = built[name]
        twin = build_model(m.name, **m.config)
        assert twin.config == m.config
        assert list(twin.state_dict()) == list(m.state_dict())


def test_options_override_and_validate():
    m = build_model("lightweight", input_size=256, anchor_sizes=[16, 32, 64], cls_loss="focal")
    assert m.config["input_size"] == 256 and m.config["cls_loss"] == "focal"
    assert m.anchor_generator.params.level_sizes() == [(16.0, 32.0, 64.0)] * 3
    with pytest.raises(ConfigError) as e:
        build_model("lightweight", no_such_option=1)
    assert e.value.key == "no_such_option"
    with pytest.raises(ConfigError) as e:
        build_model("weeddet", cls_loss="hinge")
    assert e.value.key == "cls_loss"
    with pytest.raises(ValueError, match="unknown model"):
        build_model("yolo")


def test_inverted_residual_starts_as_identity_and_then_learns():
    from agrinav.perception.models.layers import InvertedResidual

    torch.manual_seed(0)
    x = torch.randn(2, 8, 6, 6)
    for norm in ("bn", "gn", "none"):
        block = InvertedResidual(8, expansion=3, norm=norm).train()
        assert torch.equal(block(x), x), norm
        assert block.expand[0].out_channels == 24 and block.depthwise[0].groups == 24
        (block(x) - 1.0).pow(2).mean().backward()  # the zeroed last scale still gets a gradient
        last = block.project[-1] if norm != "none" else block.project[0]
        assert last.weight.grad.abs().sum() > 0, norm


def test_backbone_residual_blocks_grow_a_trained_model_without_changing_it():
    """Basic blocks appended to stages start as the identity (in training mode too, where BatchNorm uses
    the batch's statistics), then learn; their count per stage is validated."""
    torch.manual_seed(0)
    small = build_model("lightweight_ds", channels=(8, 8, 16, 16, 32), convs_per_stage=(1, 2, 2, 2, 1),
                        separable=False, fpn_channels=16, head_channels=16, head_convs=2, head_norm="bn")
    with torch.no_grad():
        for m in small.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    grown = build_model("lightweight_ds", **dict(small.config, backbone_residual_blocks=[0, 0, 1, 2, 0]))
    missing, unexpected = grown.load_state_dict(small.state_dict(), strict=False)
    assert not unexpected
    assert {k.split(".")[2] + "." + k.split(".")[3] for k in missing} == {"2.2", "3.2", "3.3"}  # stage.index
    assert all(k.startswith("backbone.stages.") for k in missing)
    x = torch.randn(2, 3, 64, 64)
    for mode in ("eval", "train"):
        getattr(small, mode)(), getattr(grown, mode)()
        with torch.no_grad():
            a, b = small(x), grown(x)
        assert torch.equal(a["cls_logits"], b["cls_logits"]), mode
        assert torch.equal(a["bbox_regression"], b["bbox_regression"]), mode
    # two 3x3 convs (no bias) + two BatchNorms per block: 16 channels twice in stage 3, once in stage 4
    per_block = lambda c: 2 * (c * c * 9 + 2 * c)  # noqa: E731
    extra = sum(p.numel() for p in grown.parameters()) - sum(p.numel() for p in small.parameters())
    assert extra == per_block(16) + 2 * per_block(16)
    grown.train()
    grown(x)["cls_logits"].sum().backward()  # the zeroed last BN scale gets a gradient: the block can learn
    assert grown.backbone.stages[2][2].bn2.weight.grad.abs().sum() > 0
    for bad in (-1, [1, 1, 1], [0, 0, -1, 0, 0]):
        with pytest.raises(ConfigError) as e:
            build_model("lightweight_ds", backbone_residual_blocks=bad)
        assert e.value.key == "backbone_residual_blocks"


@pytest.mark.parametrize("head_norm", ["bn", "none"])
def test_head_residual_blocks_grow_a_trained_model_without_changing_it(head_norm):
    torch.manual_seed(0)
    small = build_model("lightweight_ds", channels=(8, 8, 16, 16, 32), fpn_channels=16, head_channels=16,
                        head_convs=2, head_norm=head_norm)
    with torch.no_grad():  # give the BatchNorms non-trivial statistics, as a trained model has
        for m in small.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    small.eval()
    grown = build_model("lightweight_ds", **dict(small.config, head_residual_blocks=2, head_residual_expansion=2))
    missing, unexpected = grown.load_state_dict(small.state_dict(), strict=False)
    assert not unexpected and missing and all(".2." in k or ".3." in k for k in missing)
    assert len(grown.head.cls_tower) == 4 and len(grown.head.reg_tower) == 4
    grown.eval()
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        a, b = small(x), grown(x)
    assert torch.equal(a["cls_logits"], b["cls_logits"]) and torch.equal(a["bbox_regression"], b["bbox_regression"])
    extra = sum(p.numel() for p in grown.parameters()) - sum(p.numel() for p in small.parameters())
    if head_norm == "bn":  # expand, depthwise, project + BN affine
        per_block = 16 * 32 + 2 * 32 + 32 * 9 + 2 * 32 + 32 * 16 + 2 * 16
    else:  # the same convs with biases
        per_block = 16 * 32 + 32 + 32 * 9 + 32 + 32 * 16 + 16
    assert extra == 2 * 2 * per_block  # two blocks in each of the two branches
    with pytest.raises(ConfigError) as e:
        build_model("lightweight_ds", head_residual_blocks=-1)
    assert e.value.key == "head_residual_blocks"
    with pytest.raises(ConfigError) as e:
        build_model("lightweight_ds", head_residual_expansion=0)
    assert e.value.key == "head_residual_expansion"


def test_save_load_round_trip(built, tmp_path):
    m = built["lightweight_ds"]
    path = save_model(m, tmp_path / "m.pt", {"epochs": 3, "recipe": {"lr": 5e-4}, "path": tmp_path})
    raw = torch.load(path, weights_only=True)  # plain state_dict + meta
    assert raw["name"] == "lightweight_ds" and "state_dict" in raw
    m2, meta = load_model(path)
    assert meta["epochs"] == 3 and meta["recipe"] == {"lr": 5e-4}
    assert meta["class_names"] == {1: "rice", 2: "weed"} and meta["input_size"] == 256
    assert not m2.training
    x = torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        torch.testing.assert_close(m2(x)["cls_logits"], m(x)["cls_logits"])


def test_load_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(models, "BUNDLED_PATH", tmp_path / "weights" / "bundled.pt")
    with pytest.raises(models.ModelError, match="bundled detector weights not found at .*bundled.pt"):
        load_model("bundled")
    with pytest.raises(models.ModelError, match=f"not found at {tmp_path / 'weights' / 'bundled_accurate.pt'}.*"
                                                "instead of 'bundled-accurate'"):
        load_model("bundled-accurate")  # every bundled name resolves beside bundled.pt
    with pytest.raises(models.ModelError, match="no such checkpoint"):
        load_model(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(models.ModelError, match="cannot read"):
        load_model(bad)
    with pytest.raises(TypeError, match="meta.obj"):
        save_model(build_model("lightweight_ds"), tmp_path / "x.pt", {"obj": object()})


def _logit(p):
    return math.log(p / (1 - p))


def test_postprocess_per_class_thresholds_and_nms():
    neg = -20.0
    anchors = torch.tensor([[0.0, 0, 20, 20],  # rice at 0.2: below tau_rice 0.25 -> dropped
                            [40.0, 0, 60, 20],  # weed at 0.2: above tau_weed 0.15 -> kept
                            [80.0, 0, 100, 20],  # weed 0.9
                            [81.0, 0, 101, 20],  # weed 0.8, IoU 0.9 with the previous -> suppressed
                            [80.0, 1, 100, 21],  # rice 0.7 on the same spot -> kept (class-wise NMS)
                            [-10.0, -10, 10, 10]])  # rice 0.95, clipped to the image
    logits = torch.full((1, 6, 2), neg)
    logits[0, 0, 0] = _logit(0.2)
    logits[0, 1, 1] = _logit(0.2)
    logits[0, 2, 1] = _logit(0.9)
    logits[0, 3, 1] = _logit(0.8)
    logits[0, 4, 0] = _logit(0.7)
    logits[0, 5, 0] = _logit(0.95)
    d = postprocess_detections(logits, torch.zeros(1, 6, 4), anchors, (64, 128), BoxCoder())[0]
    assert d["labels"].tolist() == [1, 2, 1, 2]
    torch.testing.assert_close(d["scores"], torch.tensor([0.95, 0.9, 0.7, 0.2]))
    torch.testing.assert_close(d["boxes"][0], torch.tensor([0.0, 0.0, 10.0, 10.0]))
    torch.testing.assert_close(d["boxes"][3], anchors[1])
    # a single threshold and max_detections
    d = postprocess_detections(logits, torch.zeros(1, 6, 4), anchors, (64, 128), BoxCoder(),
                               score_thresholds=0.5, max_detections=2)[0]
    assert d["scores"].tolist() == pytest.approx([0.95, 0.9])
    # a score exactly at its class threshold is kept ("at or above", as the spraying path's rice needs)
    exact = float(torch.sigmoid(logits[0, 4, 0]))  # rice 0.7 in float32
    d = postprocess_detections(logits, torch.zeros(1, 6, 4), anchors, (64, 128), BoxCoder(),
                               score_thresholds={1: exact, 2: 0.99})[0]
    assert d["labels"].tolist() == [1, 1] and float(d["scores"][1]) == exact


def test_postprocess_keeps_the_low_score_tail_of_a_crowded_image():
    # 2,500 separate weak candidates (a dense frame at an evaluation threshold): the default pre-NMS
    # budget keeps them all, as torchvision's 1,000 per level over three levels would
    n = 2500
    x = torch.arange(n, dtype=torch.float32)[:, None] * 30.0
    anchors = torch.cat([x, torch.zeros(n, 1), x + 20, torch.full((n, 1), 20.0)], dim=1)
    logits = torch.full((1, n, 2), -20.0)
    logits[0, :, 0] = torch.logit(torch.linspace(0.9, 0.02, n))
    d = postprocess_detections(logits, torch.zeros(1, n, 4), anchors, (32, 30 * n), BoxCoder(),
                               score_thresholds=0.01, max_detections=n)[0]
    assert len(d["scores"]) == n
    assert d["num_candidates"] == n
    d = postprocess_detections(logits, torch.zeros(1, n, 4), anchors, (32, 30 * n), BoxCoder(),
                               score_thresholds=0.01, max_detections=n, pre_nms_top_k=1000)[0]
    assert len(d["scores"]) == 1000 and float(d["scores"].min()) > 0.5
    assert d["num_candidates"] == n  # the caller can see that 1,500 were dropped
    # None: no cap at all, beyond the default budget too
    m = 4000
    xm = torch.arange(m, dtype=torch.float32)[:, None] * 30.0
    am = torch.cat([xm, torch.zeros(m, 1), xm + 20, torch.full((m, 1), 20.0)], dim=1)
    lm = torch.full((1, m, 2), -20.0)
    lm[0, :, 1] = torch.logit(torch.linspace(0.9, 0.02, m))
    d = postprocess_detections(lm, torch.zeros(1, m, 4), am, (32, 30 * m), BoxCoder(), score_thresholds=0.01,
                               max_detections=m, pre_nms_top_k=None)[0]
    assert len(d["scores"]) == m and d["labels"].unique().tolist() == [2]


def test_overfit_one_image_lightweight_ds():
    torch.manual_seed(0)
    m = build_model("lightweight_ds", input_size=128)
    img = torch.randn(1, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    boxes = torch.tensor([[10.0, 12, 50, 60], [70, 20, 100, 44], [30, 80, 60, 118]])
    labels = torch.tensor([1, 2, 2])
    targets = [{"boxes": boxes, "labels": labels}]
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    history = []
    for _ in range(60):
        losses = m.loss(m(img), targets)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append(float(losses["loss"].detach()))
    assert history[-1] < 0.2 * history[0]
    # refresh BatchNorm running statistics for the final weights, then detect in eval mode
    with torch.no_grad():
        for _ in range(30):
            m(img)
    det = m.predict(img)[0]
    iou = box_iou(boxes, det["boxes"])
    for g in range(3):
        hit = (iou[g] > 0.5) & (det["labels"] == labels[g])
        assert hit.any(), f"gt box {g} not detected"


def test_onnx_export_matches_pytorch(built, tmp_path):
    """The raw outputs export to ONNX (anchors become a constant) and onnxruntime agrees with PyTorch."""
    import warnings

    import numpy as np
    import onnxruntime as ort

    m = built["lightweight_ds"]

    class Flat(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, x):
            o = self.model(x)
            return o["cls_logits"], o["bbox_regression"], o["anchors"]

    flat = Flat(m).eval()
    x = torch.randn(1, 3, 128, 128)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(flat, (x,), str(tmp_path / "m.onnx"), opset_version=17, input_names=["images"],
                          dynamo=False)
    flat.eval()  # reference in eval mode (BatchNorm running statistics), as exported
    got = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"images": x.numpy()})
    with torch.no_grad():
        ref = flat(x)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r.numpy(), atol=1e-4)


def test_lightweight_backbone_convs_start_with_he_fan_out_init():
    """Every conv of a freshly built backbone, appended basic blocks included, is drawn from
    N(0, 2 / fan_out) (torch's default would give std 1 / sqrt(3 fan_in), far smaller here)."""
    from agrinav.perception.models.backbones import LightweightBackbone

    torch.manual_seed(0)
    bb = LightweightBackbone((16, 32, 64, 128, 256), (1, 2, 2, 2, 1), residual_blocks=[0, 0, 1, 0, 0])
    convs = [m for m in bb.modules() if isinstance(m, torch.nn.Conv2d) and m.weight.numel() > 10_000]
    assert len(convs) >= 5
    for c in convs:
        fan_out = c.out_channels * c.kernel_size[0] * c.kernel_size[1] // c.groups
        assert float(c.weight.detach().std()) == pytest.approx((2.0 / fan_out) ** 0.5, rel=0.1)
