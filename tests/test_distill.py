"""Knowledge distillation: the loss against its formula, the teacher checks, and a training run with a teacher."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from agrinav.config import ConfigError  # noqa: E402
from agrinav.perception.models.distill import DistillError, check_compatible, distill_loss  # noqa: E402
from agrinav.perception.train import (DistillParams, build_from_config, load_teacher, teacher_outputs,  # noqa: E402
                                      train, with_distillation)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_train import tiny_cfg  # noqa: E402


def _outs(logits, deltas, anchors=None):
    logits, deltas = torch.tensor(logits, dtype=torch.float64), torch.tensor(deltas, dtype=torch.float64)
    n = logits.shape[1]
    return {"cls_logits": logits, "bbox_regression": deltas,
            "anchors": torch.zeros(n, 4) if anchors is None else anchors}


def test_distill_loss_matches_its_formula_by_hand():
    s = _outs([[[0.0, -1.0], [2.0, 0.5]]], [[[0.1, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0]]])
    t = _outs([[[1.0, -3.0], [-2.0, 0.0]]], [[[0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]])
    w = (1.0, 3.0)
    kd = distill_loss(s, t, normalizer=2.0, gamma=2.0, box_min_score=0.3, class_weights=torch.tensor(w))
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    cls = 0.0
    for a in range(2):
        for c in range(2):
            z, q = s["cls_logits"][0, a, c].item(), sig(t["cls_logits"][0, a, c].item())
            p = sig(z)
            bce = -(q * math.log(p) + (1 - q) * math.log(1 - p))
            cls += w[c] * abs(p - q) ** 2 * bce
    # anchor 0: teacher's best score sig(1) = 0.73 >= 0.3, SmoothL1(0.1 - 0.3) = 0.5 * 0.04; anchor 1: sig(0) = 0.5,
    # SmoothL1(2.0 - 0) = 2 - 0.5
    box = sig(1.0) * 0.5 * 0.2 ** 2 + 0.5 * (2.0 - 0.5)
    assert kd["distill_cls"].item() == pytest.approx(cls / 2.0, rel=1e-9)
    assert kd["distill_box"].item() == pytest.approx(box / 2.0, rel=1e-9)
    # the box term leaves out anchors where the teacher sees nothing (s_min above both scores)
    assert distill_loss(s, t, 2.0, box_min_score=0.9)["distill_box"].item() == 0.0
    # gamma 0 is the plain soft-label BCE; the normaliser is at least 1
    plain = distill_loss(s, t, normalizer=0.0, gamma=0.0)["distill_cls"].item()
    ref = torch.nn.functional.binary_cross_entropy_with_logits(s["cls_logits"], torch.sigmoid(t["cls_logits"]),
                                                               reduction="sum").item()
    assert plain == pytest.approx(ref, rel=1e-9)


def test_a_student_equal_to_its_teacher_pays_nothing_and_the_teacher_gets_no_gradient():
    z = torch.randn(2, 5, 2, dtype=torch.float64)
    d = torch.randn(2, 5, 4, dtype=torch.float64)
    s = {"cls_logits": z.clone().requires_grad_(True), "bbox_regression": d.clone().requires_grad_(True)}
    t = {"cls_logits": z.clone().requires_grad_(True), "bbox_regression": d.clone().requires_grad_(True)}
    kd = distill_loss(s, t, 3.0, gamma=2.0, box_min_score=0.0)
    assert kd["distill_cls"].item() == pytest.approx(0.0, abs=1e-12)
    assert kd["distill_box"].item() == pytest.approx(0.0, abs=1e-12)
    (kd["distill_cls"] + kd["distill_box"] + distill_loss(s, {k: v + 1 for k, v in t.items()}, 3.0)["distill_cls"]
     ).backward()
    assert t["cls_logits"].grad is None and t["bbox_regression"].grad is None
    assert s["cls_logits"].grad is not None and s["cls_logits"].grad.abs().sum() > 0


def test_check_compatible_names_what_differs():
    a = torch.tensor([[0.0, 0.0, 8.0, 8.0], [8.0, 0.0, 16.0, 8.0]])
    base = {"cls_logits": torch.zeros(1, 2, 2), "anchors": a}
    check_compatible(base, dict(base))
    with pytest.raises(DistillError, match="3 anchors at this input, the student 2"):
        check_compatible(base, {**base, "anchors": torch.zeros(3, 4)})
    with pytest.raises(DistillError, match="anchors differ from the student's \\(by up to 4.0 px\\)"):
        check_compatible(base, {**base, "anchors": a + 4})
    with pytest.raises(DistillError, match="teacher scores 3 classes, the student 2"):
        check_compatible(base, {**base, "cls_logits": torch.zeros(1, 2, 3)})


def _tiny_teacher(tmp_path, **options) -> Path:
    """Weights of the tiny test model (random init, seeded), saved as a teacher."""
    from agrinav.perception import models

    cfg = tiny_cfg()
    cfg.model.options.update(options)
    m = build_from_config(cfg, 96)
    return models.save_model(m, tmp_path / "teacher.pt", {"input_size": 96})


def test_load_teacher_refuses_what_cannot_teach_naming_the_key(tmp_path):
    student = build_from_config(tiny_cfg(), 96)
    assert load_teacher(tiny_cfg(), student, 96) == (None, None)  # off by default
    with pytest.raises(ConfigError, match="distill.teacher.*no such checkpoint"):
        load_teacher(tiny_cfg(distill={"teacher": str(tmp_path / "none.pt")}), student, 96)
    other = _tiny_teacher(tmp_path, anchor_base_scale=5.0)
    with pytest.raises(ConfigError, match="distill.teacher.*anchors differ.*The teacher's anchors: .*anchor_base_scale 5"
                                          ".*the student's: .*anchor_base_scale 3"):
        load_teacher(tiny_cfg(distill={"teacher": str(other)}), student, 96)
    with pytest.raises(ConfigError, match="a folder, not a weights file: give the file, e.g. .*model.pt"):
        load_teacher(tiny_cfg(distill={"teacher": str(tmp_path)}), student, 96)
    (tmp_path / "teacher.pt").unlink()
    ok = _tiny_teacher(tmp_path)
    teacher, _ = load_teacher(tiny_cfg(distill={"teacher": str(ok), "tta": "flips"}), student, 96)
    assert not teacher.training and not any(p.requires_grad for p in teacher.parameters())
    assert student.training  # the check leaves the student as it was
    s80 = build_from_config(tiny_cfg(), 80)
    with pytest.raises(ConfigError, match="distill.tta.*divide by every stride"):
        load_teacher(tiny_cfg(distill={"teacher": str(ok), "tta": "hflip"}), s80, 80)
    from agrinav.perception import models

    rn = models.build_model("retinanet", num_classes=2)
    models.save_model(rn, tmp_path / "rn.pt", {"input_size": 96})
    with pytest.raises(ConfigError, match="distill.teacher.*dense teacher.*is retinanet"):
        load_teacher(tiny_cfg(distill={"teacher": str(tmp_path / "rn.pt")}), student, 96)
    with pytest.raises(ConfigError, match="model.name.*dense student.*not retinanet"):
        load_teacher(tiny_cfg(distill={"teacher": str(ok)}), rn, 96)
    (tmp_path / "teacher.pt").unlink()
    coded = _tiny_teacher(tmp_path, box_coder_weights=[10.0, 10.0, 5.0, 5.0])  # same anchors, other deltas
    with pytest.raises(ConfigError, match="distill.teacher.*box_coder_weights \\(10.0, 10.0, 5.0, 5.0\\)"):
        load_teacher(tiny_cfg(distill={"teacher": str(coded)}), student, 96)


def test_loading_the_teacher_leaves_the_random_state_and_the_student_as_they_were(tmp_path):
    ok = _tiny_teacher(tmp_path)
    student = build_from_config(tiny_cfg(), 96)
    before = {k: v.clone() for k, v in student.state_dict().items()}
    torch.manual_seed(5)
    state = torch.random.get_rng_state()
    _, sha = load_teacher(tiny_cfg(distill={"teacher": str(ok)}), student, 96)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(before[k], v) for k, v in student.state_dict().items())
    import hashlib

    assert sha == hashlib.sha256(ok.read_bytes()).hexdigest()


def test_gamma_one_or_more_keeps_gradients_finite_where_the_two_agree():
    z = torch.tensor([[[0.3, 20.0]]], requires_grad=True)
    t = {"cls_logits": torch.tensor([[[0.3, 20.0]]]), "bbox_regression": torch.zeros(1, 1, 4)}
    for gamma in (0.0, 1.0, 2.0):
        z.grad = None
        distill_loss({"cls_logits": z, "bbox_regression": torch.zeros(1, 1, 4)}, t, 1.0, gamma)["distill_cls"].backward()
        assert torch.isfinite(z.grad).all(), gamma


def test_distill_config_values_are_checked():
    for bad, key in (({"tta": "rot90"}, "distill.tta"), ({"weight": -1.0}, "distill.weight"),
                     ({"gamma": 0.5}, "distill.gamma"),
                     ({"box_min_score": 1.5}, "distill.box_min_score"), ({"teacher": " "}, "distill.teacher")):
        with pytest.raises(ConfigError, match=key.replace(".", "\\.")):
            tiny_cfg(distill=bad)
    from agrinav.perception.detect import TTA_MODES
    from agrinav.perception.models.tta import FLIP_MODES

    assert set(TTA_MODES) == set(FLIP_MODES)


def test_with_distillation_adds_the_weighted_terms_and_pulls_the_student_to_the_teacher(tmp_path):
    torch.manual_seed(0)
    student = build_from_config(tiny_cfg(seed=1), 96)
    cfg = tiny_cfg(seed=2)
    teacher = build_from_config(cfg, 96).eval()
    x = torch.randn(2, 3, 96, 96)
    targets = [{"boxes": torch.tensor([[10.0, 10.0, 50.0, 60.0]]), "labels": torch.tensor([2])},
               {"boxes": torch.tensor([[20.0, 30.0, 70.0, 80.0]]), "labels": torch.tensor([1])}]
    p = DistillParams(teacher="x", weight=2.0, box_weight=0.5, box_min_score=0.0)
    out = student(x)
    gt = student.loss(out, targets)
    t_out = teacher_outputs(teacher, x)
    both = with_distillation(gt, out, t_out, student, p)
    kd = distill_loss(out, t_out, gt["num_pos"], p.gamma, 0.0, torch.tensor(student.loss_params.class_weights))
    assert both["loss"].item() == pytest.approx((gt["loss"] + 2.0 * (kd["distill_cls"] + 0.5 * kd["distill_box"])).item())
    assert not both["distill_cls"].requires_grad and both["loss"].requires_grad

    def gap():
        with torch.no_grad():
            s = student(x)
        return float((torch.sigmoid(s["cls_logits"]) - torch.sigmoid(t_out["cls_logits"])).abs().mean())

    before = gap()
    opt = torch.optim.Adam(student.parameters(), lr=3e-3)
    for _ in range(30):  # the distillation terms alone: they must move the student's scores onto the teacher's
        out = student(x)
        kd = distill_loss(out, t_out, 1.0, gamma=0.0, box_min_score=0.0)
        opt.zero_grad()
        (kd["distill_cls"] + kd["distill_box"]).backward()
        opt.step()
    assert gap() < 0.5 * before


def test_a_run_with_a_teacher_logs_the_distillation_terms(tmp_path):
    teacher = _tiny_teacher(tmp_path)
    summary = train(tiny_cfg(epochs=1, distill={"teacher": str(teacher), "tta": "hflip"}), tmp_path / "run")
    rows = list(csv.DictReader(open(tmp_path / "run" / "train_log.csv")))
    assert float(rows[0]["train_distill_cls"]) > 0
    assert "train_distill_box" in rows[0]
    assert summary["epochs_done"] == 1
    from agrinav.perception import models

    _, meta = models.load_model(tmp_path / "run" / "model.pt")
    assert meta["training"]["distill"]["teacher"] == str(teacher)  # the weights say who taught them
    assert meta["teacher_sha256"] == __import__("hashlib").sha256(teacher.read_bytes()).hexdigest()
    plain = train(tiny_cfg(epochs=1), tmp_path / "plain")
    assert "train_distill_cls" not in plain["history"][0]


def test_a_run_with_a_teacher_resumes_exactly_and_not_with_another_teacher(tmp_path):
    from test_train import assert_same_weights, state

    teacher = _tiny_teacher(tmp_path)
    cfg = dict(epochs=2, distill={"teacher": str(teacher), "tta": "hflip", "weight": 2.0})
    train(tiny_cfg(**cfg), tmp_path / "full")
    train(tiny_cfg(**cfg), tmp_path / "part", stop_after_epoch=1)
    train(tiny_cfg(**cfg), tmp_path / "part", resume=True)
    assert_same_weights(state(tmp_path / "full" / "last.pt"), state(tmp_path / "part" / "last.pt"))
    train(tiny_cfg(**cfg), tmp_path / "again", stop_after_epoch=1)
    taught_by = teacher.read_bytes()
    (tmp_path / "teacher.pt").unlink()
    _tiny_teacher(tmp_path, fpn_channels=16, head_channels=8)  # another model in the same file
    from agrinav.perception.train import TrainInputError

    with pytest.raises(TrainInputError, match="taught by a teacher file with sha256 .* resume with the same teacher"):
        train(tiny_cfg(**cfg), tmp_path / "again", resume=True)
    # the teacher may not be dropped, added or re-weighted on resume: the run's record would be wrong
    teacher.write_bytes(taught_by)
    with pytest.raises(TrainInputError, match="taught by distill.teacher=.*resume it with that teacher.*model.init="):
        train(tiny_cfg(epochs=2), tmp_path / "again", resume=True)
    with pytest.raises(TrainInputError, match="distill.weight \\(2.0 -> 1.0\\)"):
        train(tiny_cfg(**{**cfg, "distill": {**cfg["distill"], "weight": 1.0}}), tmp_path / "again", resume=True)
    train(tiny_cfg(epochs=2), tmp_path / "untaught", stop_after_epoch=1)
    with pytest.raises(TrainInputError, match="trained without a teacher; resume it without distill.teacher"):
        train(tiny_cfg(**cfg), tmp_path / "untaught", resume=True)


def test_resuming_a_run_from_before_distillation_reports_no_change():
    from agrinav import config as cfglib
    from agrinav.perception.train import TrainConfig, _changed_keys, _with_defaults

    now = cfglib.to_dict(tiny_cfg())
    saved = {k: v for k, v in now.items() if k != "distill"}  # a checkpoint written before the block existed
    assert "distill" in _changed_keys(saved, now)  # the false warning it gave
    assert _changed_keys(_with_defaults(saved, cfglib.to_dict(TrainConfig())), now) == []
    taught = cfglib.to_dict(tiny_cfg(distill={"teacher": "t.pt"}))
    assert _changed_keys(_with_defaults(saved, cfglib.to_dict(TrainConfig())), taught) == ["distill.teacher"]
