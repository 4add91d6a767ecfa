"""Per-level BatchNorm in the shared head and the re-estimation of head norm statistics."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from agrinav.config import ConfigError  # noqa: E402
from agrinav.perception.models import build_model, load_model, save_model  # noqa: E402
from agrinav.perception.models.calibrate import calibrate_head_norms, head_batch_norms, with_level_norms  # noqa: E402
from agrinav.perception.models.layers import LevelBatchNorm  # noqa: E402

SMALL = dict(input_size=64, channels=[8, 8, 16, 16, 32], convs_per_stage=1, separable=False, fpn_channels=16,
             head_channels=16, head_convs=2, head_norm="bn", head_separable=True)


def _trained_like(**kw):
    torch.manual_seed(0)
    m = build_model("lightweight_ds", **SMALL, **kw)
    with torch.no_grad():  # statistics as after training, not the init's 0 / 1
        for bn in m.modules():
            if isinstance(bn, torch.nn.BatchNorm2d):
                bn.running_mean.uniform_(-0.3, 0.3)
                bn.running_var.uniform_(0.5, 2.0)
                bn.weight.uniform_(0.5, 1.5)
    return m.eval()


def test_a_shared_norm_model_converts_to_level_norms_with_identical_outputs():
    m = _trained_like()
    lv = with_level_norms(m)
    assert sum(isinstance(x, LevelBatchNorm) for x in lv.head.modules()) == 8  # 2 towers x 2 sep. convs x 2
    assert all(len(x.norms) == 3 for x in lv.head.modules() if isinstance(x, LevelBatchNorm))
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        a, b = m(x), lv(x)
    torch.testing.assert_close(a["cls_logits"], b["cls_logits"])
    torch.testing.assert_close(a["bbox_regression"], b["bbox_regression"])
    assert with_level_norms(lv) is lv


def test_each_level_is_normalised_by_its_own_statistics_after_calibration():
    m = with_level_norms(_trained_like(p2_level=True))
    g = torch.Generator().manual_seed(0)
    batches = [torch.randn(4, 3, 64, 64, generator=g) for _ in range(3)]
    n = calibrate_head_norms(m, batches)
    assert n == 12 and not m.training
    ln = next(x for x in m.head.modules() if isinstance(x, LevelBatchNorm))
    assert len(ln.norms) == 4
    # the first norm's input per level, recomputed by hand over the three batches
    seen = {}
    def hook(mod, inp, out):
        seen.setdefault(mod.level, []).append(inp[0])
    h = ln.register_forward_hook(hook)
    with torch.no_grad():
        for x in batches:
            m(x)
    h.remove()
    for level, xs in seen.items():
        mean = torch.stack([t.mean((0, 2, 3)) for t in xs]).mean(0)
        var = torch.stack([t.var((0, 2, 3), unbiased=True) for t in xs]).mean(0)
        torch.testing.assert_close(ln.norms[level].running_mean, mean, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(ln.norms[level].running_var, var, rtol=1e-4, atol=1e-5)
    means = torch.stack([ln.norms[i].running_mean for i in range(4)])
    assert (means[0] - means[1]).abs().max() > 1e-4  # the levels' statistics differ


def test_calibration_changes_only_the_head_norms():
    m = _trained_like()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    calibrate_head_norms(m, [torch.randn(2, 3, 64, 64)])
    after = m.state_dict()
    head_bn = {n for n, mod in m.named_modules() if isinstance(mod, torch.nn.BatchNorm2d) and n.startswith("head.")}
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.rsplit(".", 1)[0] in head_bn for k in changed)
    assert all(k.endswith(("running_mean", "running_var", "num_batches_tracked")) for k in changed)
    with pytest.raises(ValueError, match="no calibration images"):
        calibrate_head_norms(m, [])


def test_level_norms_need_batch_norm_and_the_right_level_count():
    with pytest.raises(ConfigError, match="head_level_norms"):
        build_model("lightweight_ds", **{**SMALL, "head_norm": "gn"}, head_level_norms=True)
    m = build_model("lightweight_ds", **SMALL, head_level_norms=True)
    feats = [torch.randn(1, 16, 8, 8), torch.randn(1, 16, 4, 4)]
    with pytest.raises(ValueError, match="norms for 3 pyramid levels, got 2"):
        m.head(feats)


def test_level_norm_model_trains_saves_and_loads(tmp_path):
    m = build_model("lightweight_ds", **SMALL, head_level_norms=True, p2_level=True)
    out = m(torch.randn(2, 3, 64, 64))
    loss = m.loss(out, [{"boxes": torch.tensor([[8.0, 8.0, 30.0, 30.0]]), "labels": torch.tensor([1])}] * 2)
    loss["loss"].backward()
    assert all(bn.weight.grad is not None for bn in head_batch_norms(m))  # every level's copy trained
    p = save_model(m, tmp_path / "m.pt")
    back, _ = load_model(p)
    x = torch.randn(1, 3, 64, 64)
    m.eval()
    with torch.no_grad():
        torch.testing.assert_close(back(x)["cls_logits"], m(x)["cls_logits"])


def test_calibrate_command_writes_a_loadable_model(tmp_path, capsys):
    from agrinav.perception.cli import main

    p = save_model(_trained_like(), tmp_path / "m.pt", {"input_size": 64})
    out = tmp_path / "cal.pt"
    assert main(["calibrate", "--model", str(p), "--data", "synthetic:5:6:64", "--level-norms", "--batch-size", "4",
                 "--out", str(out)]) == 0
    assert "re-estimated on 6 images (one per pyramid level)" in capsys.readouterr().out
    m, meta = load_model(out)
    assert meta["head_norm_calibration"] == {"from": str(p), "data": ["synthetic:5:6:64"], "images": 6,
                                             "level_norms": True}
    assert any(isinstance(x, LevelBatchNorm) for x in m.head.modules())
    assert main(["calibrate", "--model", str(tmp_path / "missing.pt"), "--data", "synthetic:5:2:64",
                 "--out", str(out)]) != 0
    assert "missing.pt" in capsys.readouterr().err


def test_level_statistics_show_the_shared_norm_mismatch_and_its_repair():
    from agrinav.perception.models.calibrate import level_statistics

    g = torch.Generator().manual_seed(1)
    batches = [torch.randn(4, 3, 64, 64, generator=g) for _ in range(2)]
    m = _trained_like()
    before = level_statistics(m, batches)
    assert [r["level"] for r in before] == [0, 1, 2]
    assert max(abs(r["variance_ratio"] - 1) for r in before) > 0.2  # the made-up running stats fit no level
    lv = with_level_norms(m)
    calibrate_head_norms(lv, batches)
    after = level_statistics(lv, batches)
    for r in after:  # calibrated on these very batches: each level's own statistics (unbiased var: ratio ~1)
        assert r["variance_ratio"] == pytest.approx(1.0, abs=0.05) and r["mean_offset"] < 1e-3


def test_per_level_norms_warm_start_a_model_with_shared_ones():
    from agrinav.perception.models.layers import shared_norm_state

    lv = with_level_norms(_trained_like())
    calibrate_head_norms(lv, [torch.randn(2, 3, 64, 64)])
    plain = build_model("lightweight_ds", **SMALL)
    missing, unexpected = plain.load_state_dict(shared_norm_state(lv.state_dict(), plain), strict=False)
    assert missing == [] and unexpected == []
    ln = next(m for m in lv.head.modules() if isinstance(m, LevelBatchNorm))
    bn = plain.head.cls_tower[0][0][1]
    torch.testing.assert_close(bn.weight, ln.norms[0].weight)  # scale and shift: every copy's (all equal)
    torch.testing.assert_close(bn.running_mean, torch.stack([n.running_mean for n in ln.norms]).mean(0))
    # a model with level norms keeps them as they are
    again = with_level_norms(build_model("lightweight_ds", **SMALL))
    assert shared_norm_state(lv.state_dict(), again).keys() == lv.state_dict().keys()
