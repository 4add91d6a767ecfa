"""Training: configs, a tiny run, exact resume (in process and after killing a subprocess), bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

torch = pytest.importorskip("torch")

from agrinav.config import ConfigError  # noqa: E402
from agrinav.perception import cli  # noqa: E402
from agrinav.perception.train import (TrainConfig, load_config, sampling_weights, shipped_config,  # noqa: E402
                                      train)

REPO = Path(__file__).resolve().parents[1]

TINY = {
    "recipe": "tiny",
    "model": {"name": "lightweight_ds", "input_size": 96,
              "options": {"channels": [8, 8, 16, 16, 32], "convs_per_stage": 1, "separable": False,
                          "fpn_channels": 16, "head_channels": 16, "head_convs": 1, "head_norm": "bn",
                          "head_separable": False}},
    "data": {"train": ["synthetic:0:8:96"], "val": ["synthetic:1:4:96"], "augment_params": {"hue": 0.0}},
    "optim": {"name": "adam", "lr": 0.002},
    "schedule": {"name": "cosine", "warmup_iters": 2},
    "eval": {"map": False},
    "epochs": 3,
    "batch_size": 4,
    "seed": 3,
    "threads": 1,
    "progress": False,
}


def tiny_cfg(**over) -> TrainConfig:
    from agrinav import config as cfglib

    d = json.loads(json.dumps(TINY))
    d.update(over)
    return cfglib.from_dict(TrainConfig, d)


def write_tiny(path: Path, **over) -> Path:
    d = json.loads(json.dumps(TINY))
    d.update(over)
    path.write_text(yaml.safe_dump(d))
    return path


def state(path: Path) -> dict:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return ck["model"] if "model" in ck else ck["state_dict"]


def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"weights differ in {k}"


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """An uninterrupted 3-epoch tiny run (the reference for the resume tests)."""
    out = tmp_path_factory.mktemp("full")
    summary = train(tiny_cfg(), out)
    return out, summary


# ------------------------------------------------------------------------------------------ configs


def test_shipped_recipes_load_and_match_the_spec():
    w = load_config(shipped_config("train_weeddet"))
    assert (w.model.name, w.optim.name, w.optim.lr, w.optim.momentum, w.optim.weight_decay) == (
        "weeddet", "sgd", 0.01, 0.9, 1e-4)
    assert (w.batch_size, w.optim.clip_norm, w.schedule.name, w.model.input_size) == (
        2, 1.0, "cosine_restarts", [600, 1000])
    b = load_config(shipped_config("train_baseline"))
    assert (b.model.name, b.optim.lr, b.schedule.name, b.schedule.step_epochs, b.schedule.gamma, b.epochs) == (
        "retinanet", 0.001, "step", [9], 0.1, 12)
    lw = load_config(shipped_config("train_lightweight"))
    assert (lw.optim.name, lw.optim.lr, lw.schedule.name, lw.optim.weight_decay, lw.optim.clip_norm, lw.epochs) == (
        "adam", 5e-4, "cosine", 1e-4, 1.0, 12)
    assert (lw.batch_size, lw.batch_size_gpu, lw.model.input_size, lw.model.input_size_gpu) == (4, 16, 192, 512)
    assert lw.data.weed_oversample == 5.0
    assert load_config(shipped_config("train_bundled")).model.input_size == 512


def test_every_shipped_recipe_loads_and_builds_its_model(monkeypatch):
    """Each ``train_*.yaml`` parses, and its model options build the model it names; the bundled stages
    that warm-start name their init (and a teacher) by run path (none by "bundled", whose file changes between
    stages)."""
    from agrinav.perception.models import build_model
    from agrinav.perception.train import shipped_configs

    monkeypatch.setenv("AGRINAV_DATA_DIR", "/data")
    names = shipped_configs()
    assert {"train_bundled", "train_bundled_grow", "train_bundled_accurate"} <= set(names)
    for name in names:
        cfg = load_config(shipped_config(name))
        if name.startswith("train_bundled") and cfg.model.init is not None:
            assert cfg.model.init.startswith("runs/"), (name, cfg.model.init)
        if cfg.distill.teacher is not None:  # a teacher too: "bundled-accurate" names another file later
            assert cfg.distill.teacher.startswith("runs/"), (name, cfg.distill.teacher)
        if cfg.model.name.startswith("lightweight"):
            build_model(cfg.model.name, input_size=cfg.model.input_size, **cfg.model.options)
    acc = load_config(shipped_config("train_bundled_accurate")).model
    assert acc.options["head_level_norms"] and acc.options["head_residual_blocks"] == 1


def test_unknown_key_is_refused_naming_it(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(write_tiny(tmp_path / "c.yaml"), ["optim.lrr=0.1"])
    assert e.value.key == "optim.lrr"
    with pytest.raises(ConfigError) as e:
        load_config(write_tiny(tmp_path / "c.yaml"), ["schedule.name=linear"])
    assert e.value.key == "schedule.name"
    with pytest.raises(ConfigError) as e:
        load_config(write_tiny(tmp_path / "c.yaml"), ["data.augment_params={hue_p: 0.1}"])
    assert e.value.key == "data.augment_params.hue_p"


def test_cli_config_error_exit_2(tmp_path, capsys):
    rc = cli.main(["train", "--config", str(write_tiny(tmp_path / "c.yaml")), "--set", "epochs=0",
                   "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "epochs" in err[0]


def test_weed_images_are_oversampled_five_times():
    from agrinav.perception.data import open_dataset

    ds = open_dataset("synthetic:0:12:64")
    w = sampling_weights([ds], 5.0, 0)
    weed = np.array([s.has_weed for s in ds.samples])
    assert weed.any() and (~weed).any()
    assert np.allclose(w[weed] / w[~weed].max(), 5.0)
    w2 = sampling_weights([ds, ds], 1.0, 0, [1.0, 3.0])
    assert np.allclose(w2[len(ds):], 3 * w2[:len(ds)])


# ------------------------------------------------------------------------------------------ training


def test_tiny_run_writes_logs_checkpoints_and_a_loadable_model(full_run):
    from agrinav.perception.detect import load_detector

    out, summary = full_run
    assert summary["epochs_done"] == 3 and summary["finished"]
    for f in ("config.yaml", "last.pt", "best.pt", "model.pt", "train_log.csv", "train_curves.png", "summary.json"):
        assert (out / f).is_file(), f
    rows = (out / "train_log.csv").read_text().strip().splitlines()
    assert rows[0].startswith("epoch,lr,train_loss") and len(rows) == 4
    hist = summary["history"]
    assert all(np.isfinite(h["train_loss"]) and np.isfinite(h["val_loss"]) for h in hist)
    det = load_detector(out / "model.pt")
    assert det.input_size == 96 and det.meta["recipe"] == "tiny"
    d = det.predict(np.zeros((120, 80, 3), np.uint8), score_threshold=0.0)
    assert d["boxes"].shape[1] == 4 and (d["boxes"][:, [0, 2]] <= 80 + 1e-6).all()


def test_refuses_to_overwrite_a_run_and_to_resume_nothing(full_run, tmp_path):
    from agrinav.perception.train import TrainInputError

    out, _ = full_run
    with pytest.raises(TrainInputError, match="--resume"):
        train(tiny_cfg(), out)
    with pytest.raises(TrainInputError, match="nothing to resume"):
        train(tiny_cfg(), tmp_path / "empty", resume=True)


def test_resume_in_process_equals_uninterrupted(full_run, tmp_path):
    out, _ = full_run
    part = train(tiny_cfg(), tmp_path, stop_after_epoch=1)
    assert part["interrupted"] and part["epochs_done"] == 1
    assert torch.load(tmp_path / "last.pt", weights_only=False)["epoch"] == 1
    done = train(tiny_cfg(), tmp_path, resume=True)
    assert done["epochs_done"] == 3 and [h["epoch"] for h in done["history"]] == [1, 2, 3]
    assert_same_weights(state(out / "last.pt"), state(tmp_path / "last.pt"))
    # no val mAP here: the final model is the last epoch's, not the interrupted run's first
    assert_same_weights(state(out / "model.pt"), state(tmp_path / "model.pt"))
    ref = [h["train_loss"] for h in json.loads((out / "summary.json").read_text())["history"]]
    assert [h["train_loss"] for h in done["history"]] == ref


def test_resume_after_killing_the_process_is_exact(full_run, tmp_path):
    """Kill a CLI training subprocess after its first checkpoint, resume it, compare with the reference."""
    ref_out, _ = full_run
    cfg = write_tiny(tmp_path / "tiny.yaml")
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # polled every 10 ms: the kill lands after epoch 1's checkpoint, well before epoch 3 ends
    proc = subprocess.Popen([sys.executable, "-m", "agrinav.perception.cli", "train", "--config", str(cfg),
                             "--out", str(run)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ck = run / "last.pt"
    t0 = time.time()
    try:
        while not ck.exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.time() - t0 < 120, "no checkpoint after 120 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    done_epochs = torch.load(ck, weights_only=False)["epoch"]
    assert 1 <= done_epochs < 3, f"killed after {done_epochs} epochs: the run was not interrupted"
    assert proc.returncode == -signal.SIGKILL
    rc = cli.main(["train", "--config", str(cfg), "--out", str(run), "--resume"])
    assert rc == 0
    s = json.loads((run / "summary.json").read_text())
    assert s["epochs_done"] == 3 and [h["epoch"] for h in s["history"]] == [1, 2, 3]
    assert_same_weights(state(ref_out / "last.pt"), state(run / "last.pt"))


# ------------------------------------------------------------------------------------------ bad input


def _png(path: Path, w: int = 64, h: int = 48) -> None:
    from PIL import Image

    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path)


def _xml(path: Path, fname: str, objects, w: int = 64, h: int = 48, size: bool = True) -> None:
    objs = "".join(
        f"<object><name>{n}</name><bndbox><xmin>{b[0]}</xmin><ymin>{b[1]}</ymin><xmax>{b[2]}</xmax>"
        f"<ymax>{b[3]}</ymax></bndbox></object>" if b is not None else f"<object><name>{n}</name></object>"
        for n, b in objects)
    sz = f"<size><width>{w}</width><height>{h}</height><depth>3</depth></size>" if size else ""
    path.write_text(f"<annotation><filename>{fname}</filename>{sz}{objs}</annotation>")


def voc_set(root: Path, bad: str | None) -> Path:
    """Three good samples plus one with the problem ``bad``."""
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    for i in range(3):
        _png(root / "images" / f"ok{i}.png")
        _xml(root / "annotations" / f"ok{i}.xml", f"ok{i}.png", [("rice", (5, 5, 30, 30)), ("weed", (30, 10, 60, 40))])
    if bad == "corrupt":
        (root / "images" / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
        _xml(root / "annotations" / "bad.xml", "bad.png", [("rice", (5, 5, 30, 30))])
    elif bad == "missing_field":
        _png(root / "images" / "bad.png")
        _xml(root / "annotations" / "bad.xml", "bad.png", [("rice", None)])
    elif bad == "outside":
        _png(root / "images" / "bad.png")
        _xml(root / "annotations" / "bad.xml", "bad.png", [("rice", (100, 100, 140, 140))])
    elif bad == "unknown_class":
        _png(root / "images" / "bad.png")
        _xml(root / "annotations" / "bad.xml", "bad.png", [("tractor", (5, 5, 30, 30))])
    return root


BAD_CASES = {"corrupt": "bad.png", "missing_field": "bad.xml", "outside": "bad.xml", "unknown_class": "bad.xml"}


@pytest.mark.parametrize("bad", sorted(BAD_CASES))
def test_bad_training_input_gives_one_line_naming_the_file(tmp_path, capsys, bad):
    root = voc_set(tmp_path / "voc", bad)
    cfg = write_tiny(tmp_path / "c.yaml", data={"train": [f"voc:{root}"], "val_fraction": 0.0})
    rc = cli.main(["train", "--config", str(cfg), "--out", str(tmp_path / "o"), "--set", "epochs=1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("agrinav train: error:")
    assert BAD_CASES[bad] in err[0]


@pytest.mark.parametrize("bad", ["corrupt", "unknown_class"])
def test_skip_bad_counts_and_lists_the_skips(tmp_path, capsys, bad):
    root = voc_set(tmp_path / "voc", bad)
    out = tmp_path / "o"
    cfg = write_tiny(tmp_path / "c.yaml", data={"train": [f"voc:{root}"], "val_fraction": 0.0})
    rc = cli.main(["train", "--config", str(cfg), "--out", str(out), "--set", "epochs=1", "--skip-bad"])
    assert rc == 0
    skipped = json.loads((out / "skipped.json").read_text())
    assert len(skipped) == 1 and BAD_CASES[bad] in skipped[0]["file"] and skipped[0]["reason"]
    assert json.loads((out / "summary.json").read_text())["train_images"] == 3
    assert "skipped 1 bad samples" in capsys.readouterr().out


@pytest.mark.parametrize("cache", [0, 768])
def test_training_writes_what_the_reader_dropped(tmp_path, cache):
    root = voc_set(tmp_path / "voc", None)
    _png(root / "images" / "thin.png")
    _xml(root / "annotations" / "thin.xml", "thin.png", [("weed", (5, 5, 5.5, 30))])  # degenerate: image excluded
    out = tmp_path / "o"
    spec = f"voc:{root}"
    # with cache_max_side the images are decoded into a new dataset, which must keep the reader's report
    summary = train(tiny_cfg(epochs=1, data={"train": [spec], "val_fraction": 0.0, "cache_max_side": cache}), out)
    assert summary["train_images"] == 3
    assert summary["dropped"] == {"data.train[0]": {"degenerate_box": 1, "no_valid_box": 1}}
    rep = json.loads((out / "data_report.json").read_text())["data.train[0]"]
    assert rep["spec"] == spec
    assert sorted((Path(e["file"]).name, e["reason"]) for e in rep["entries"]) == [
        ("thin.xml", "degenerate_box"), ("thin.xml", "no_valid_box")]


def test_early_stop_ends_the_run_when_val_loss_stops_improving(tmp_path):
    # min_delta larger than any loss: the second epoch cannot count as an improvement, so patience 1
    # stops the run after it, whatever the losses are
    out = tmp_path / "o"
    s = train(tiny_cfg(epochs=5, early_stop={"patience": 1, "min_delta": 1e9}), out)
    assert s["epochs_done"] == 2 and s["finished"] and s["stop_reason"].startswith("early stop: val loss")
    assert len(s["history"]) == 2 and (out / "model.pt").is_file()
    # patience 0 never stops early
    s = train(tiny_cfg(epochs=3, early_stop={"patience": 0, "min_delta": 1e9}), tmp_path / "o2")
    assert s["epochs_done"] == 3 and s["stop_reason"] is None


def test_empty_dataset_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "voc" / "images").mkdir(parents=True)
    (tmp_path / "voc" / "annotations").mkdir()
    cfg = write_tiny(tmp_path / "c.yaml", data={"train": [f"voc:{tmp_path / 'voc'}"]})
    rc = cli.main(["train", "--config", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "voc" in err[0] and ("no usable samples" in err[0] or "no images" in err[0])


def test_unset_environment_variable_in_a_spec_is_named(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("AGRINAV_NO_SUCH_DIR", raising=False)
    cfg = write_tiny(tmp_path / "c.yaml", data={"train": ["cwfid:${AGRINAV_NO_SUCH_DIR}/cwfid:train"]})
    rc = cli.main(["train", "--config", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "data.train[0]" in err and "AGRINAV_NO_SUCH_DIR" in err


def test_difficult_boxes_are_trained_unless_asked_and_always_ignored_in_validation():
    from agrinav.perception.train import prepare_data

    def flags(cfg):
        p = prepare_data(cfg)
        return (sum(int(s.difficult.sum()) for d in p.train_sets for s in d.samples),
                sum(int(s.difficult.sum()) for d in p.val_sets for s in d.samples))

    data = {"train": ["synthetic:0:8:96"], "val": ["synthetic:1:8:96"], "augment_params": {"hue": 0.0}}
    trained, val = flags(tiny_cfg(data=data))
    assert trained == 0 and val > 0  # default: learned as ordinary boxes; validation keeps the protocol
    ignored, val2 = flags(tiny_cfg(data={**data, "ignore_difficult": True}))
    assert ignored > 0 and val2 == val


# ------------------------------------------------------------------------------------- weight average


def test_ema_follows_its_formula_for_parameters_and_buffers():
    from agrinav.perception.train import make_ema

    assert make_ema(torch.nn.Linear(2, 1), 0.0) is None
    net = torch.nn.Sequential(torch.nn.Linear(2, 1), torch.nn.BatchNorm1d(1))
    ema = make_ema(net, 0.9)
    w = []
    for k in range(3):
        with torch.no_grad():
            net[0].weight.fill_(float(k + 1))
            net[1].running_mean.fill_(10.0 * (k + 1))
        ema.update_parameters(net)
        w.append(float(k + 1))
    # first update copies, then theta_avg <- 0.9 theta_avg + 0.1 theta
    want = 1.0
    for x in w[1:]:
        want = 0.9 * want + 0.1 * x
    assert torch.allclose(ema.module[0].weight, torch.full((1, 2), want))
    assert torch.allclose(ema.module[1].running_mean, torch.full((1,), 10.0 * want))
    assert not torch.allclose(ema.module[0].weight, net[0].weight)


def test_ema_run_saves_the_average_and_resumes_exactly(tmp_path):
    cfg = tiny_cfg(ema={"decay": 0.9})
    ref = train(cfg, tmp_path / "ref")
    ck = torch.load(tmp_path / "ref" / "last.pt", map_location="cpu", weights_only=False)
    avg = {k[len("module."):]: v for k, v in ck["ema"].items() if k.startswith("module.")}
    saved = state(tmp_path / "ref" / "model.pt")
    assert_same_weights(saved, avg)  # model.pt is the average ...
    floats = [k for k, v in avg.items() if v.is_floating_point()]
    assert any(not torch.equal(avg[k], ck["model"][k]) for k in floats)  # ... not the trained weights
    assert_same_weights(state(tmp_path / "ref" / "model_trained.pt"), ck["model"])  # which are kept beside it
    # validation scored the average, not the trained weights
    from agrinav.perception.detect import load_detector
    from agrinav.perception.train import _epoch_loss, _torch_sets, _TorchView, prepare_data

    val = prepare_data(cfg).val_sets
    view = _TorchView(val, _torch_sets(val, 96, False, False))
    loss = {k: _epoch_loss(load_detector(tmp_path / "ref" / k).model, view, range(len(view)), 4, torch.device("cpu"),
                           0, True)["loss"] for k in ("model.pt", "model_trained.pt")}
    assert ref["history"][-1]["val_loss"] == pytest.approx(loss["model.pt"], rel=1e-5)
    assert loss["model_trained.pt"] != pytest.approx(loss["model.pt"], rel=1e-5)

    part = train(cfg, tmp_path / "part", stop_after_epoch=1)
    assert part["interrupted"]
    train(cfg, tmp_path / "part", resume=True)
    assert_same_weights(state(tmp_path / "part" / "model.pt"), saved)  # the average resumed exactly


def test_resuming_a_plain_run_with_ema_is_refused(tmp_path):
    from agrinav.perception.train import TrainInputError

    train(tiny_cfg(), tmp_path, stop_after_epoch=1)
    with pytest.raises(TrainInputError, match=r"ema.decay \(0.0 -> 0.9\)"):
        train(tiny_cfg(ema={"decay": 0.9}), tmp_path, resume=True)


def test_ema_decay_out_of_range_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match="ema.decay"):
        tiny_cfg(ema={"decay": 1.0})


def test_validation_keeps_images_without_a_box_and_training_drops_them(tmp_path):
    """Background-only frames count in validation (detections there are false positives, as in agrinav
    eval), split off or given as data.val; training excludes them, as the spec does, and reports them."""
    from agrinav.perception.train import prepare_data

    root = voc_set(tmp_path / "voc", None)
    for i in range(12):
        _png(root / "images" / f"bare{i}.png")
        _xml(root / "annotations" / f"bare{i}.xml", f"bare{i}.png", [])
    data = {"train": [f"voc:{root}"], "val_fraction": 0.5, "augment_params": {"hue": 0.0}}
    p = prepare_data(tiny_cfg(data=data))
    train_n = [len(s.labels) for d in p.train_sets for s in d.samples]
    val_n = [len(s.labels) for d in p.val_sets for s in d.samples]
    assert train_n and all(train_n) and 0 in val_n  # the bare frames went to validation only
    assert len(train_n) + len(val_n) - val_n.count(0) == 3  # and every annotated one to one side
    dropped = [f for f, r, d in p.train_sets[0].report.entries if r == "no_valid_box"]
    assert len(dropped) == 12 - val_n.count(0) and all("bare" in f for f in dropped)
    # a data.val folder keeps them too
    p = prepare_data(tiny_cfg(data={"train": ["synthetic:0:4:96"], "val": [f"voc:{root}"],
                                    "augment_params": {"hue": 0.0}}))
    assert sum(len(d) for d in p.val_sets) == 15
    # all of a training set without a box: named
    bare = tmp_path / "bare"
    (bare / "images").mkdir(parents=True)
    (bare / "annotations").mkdir()
    for i in range(3):
        _png(bare / "images" / f"b{i}.png")
        _xml(bare / "annotations" / f"b{i}.xml", f"b{i}.png", [])
    from agrinav.perception.train import TrainInputError

    with pytest.raises(TrainInputError, match="no image with a valid box"):
        prepare_data(tiny_cfg(data={"train": [f"voc:{bare}"], "val_fraction": 0.5}))


def test_an_interrupted_run_validates_and_selects_as_an_uninterrupted_one(tmp_path):
    """eval.every 2 over 3 epochs with val mAP: stopping after epoch 1 must not add a validation there,
    nor make epoch 1 the best model, so the resumed run ends with the uninterrupted run's model.pt."""
    cfg = tiny_cfg(eval={"map": True, "every": 2})
    ref = train(cfg, tmp_path / "ref")
    train(cfg, tmp_path / "part", stop_after_epoch=1)
    done = train(cfg, tmp_path / "part", resume=True)
    assert [h["val_loss"] is None for h in ref["history"]] == [True, False, False]
    assert [h["val_loss"] is None for h in done["history"]] == [True, False, False]
    assert done["best"] == ref["best"]
    assert_same_weights(state(tmp_path / "part" / "model.pt"), state(tmp_path / "ref" / "model.pt"))


def test_data_preparation_shows_progress_unless_off(capfd, tmp_path, monkeypatch):
    """Rendering a synthetic training set takes minutes silently at the start of a run: with progress on
    (the default) it shows a bar naming the set, and the preflight, caching and validation do too; with
    ``progress: false`` nothing is written to stderr."""
    import agrinav.progress
    from agrinav.perception.train import prepare_data

    monkeypatch.setattr(agrinav.progress, "BAR_DELAY_S", 0.0)  # these tiny steps take less than the delay
    data = {"train": ["synthetic:0:6:96"], "val": ["synthetic:1:2:96"], "cache_max_side": 64,
            "augment_params": {"hue": 0.0}}
    prepare_data(tiny_cfg(data=data, progress=True))
    err = capfd.readouterr().err
    assert "rendering synthetic:0:6" in err and "rendering synthetic:1:2" in err
    assert "checking synthetic:0:6:96" in err and "caching data.train[0]" in err and "caching data.val[0]" in err
    prepare_data(tiny_cfg(data=data, progress=False))
    assert capfd.readouterr().err == ""
    train(tiny_cfg(data=data, progress=True, epochs=1, max_iters_per_epoch=1, eval={"map": True}),
          tmp_path / "run")
    err = capfd.readouterr().err
    assert "val loss:" in err and "eval synthetic:1:2:96" in err  # the bars' names, not the log line


def test_resume_refusals_found_by_the_audit(tmp_path):
    """A finished run, a changed epoch selection, and a run folder without its best.pt (only last.pt
    copied over) are refused at the start, each naming what to do; they used to claim to resume, compare
    one metric with another, or crash with a traceback after all epochs had run."""
    import shutil

    from agrinav.perception.train import TrainInputError

    done = tmp_path / "done"
    train(tiny_cfg(epochs=1), done)
    with pytest.raises(TrainInputError, match=r"has finished \(all 1 epochs ran.*nothing to resume.*model.init="):
        train(tiny_cfg(epochs=1), done, resume=True)
    by_loss = {"map": False, "select": "val_loss"}
    part = tmp_path / "part"
    train(tiny_cfg(eval=by_loss), part, stop_after_epoch=1)
    with pytest.raises(TrainInputError, match=r"eval.select \('val_loss' -> 'last'\)"):
        train(tiny_cfg(eval={"map": False, "select": "last"}), part, resume=True)
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copy(part / "last.pt", moved / "last.pt")
    with pytest.raises(TrainInputError, match=r"best.pt is missing: the run's best epoch so far \(1\)"):
        train(tiny_cfg(eval=by_loss), moved, resume=True)
    shutil.copy(part / "best.pt", moved / "best.pt")
    assert train(tiny_cfg(eval=by_loss), moved, resume=True)["epochs_done"] == 3 and (moved / "model.pt").is_file()


def test_the_early_stop_reason_names_min_delta_when_it_blocked_the_improvement(tmp_path):
    res = train(tiny_cfg(epochs=4, early_stop={"patience": 1, "min_delta": 100.0}), tmp_path)
    assert "by min_delta 100 for 1 epochs" in res["stop_reason"]


def test_a_second_writer_is_refused_while_a_run_holds_its_folder(tmp_path):
    """The run folder's lock: while a process trains into it, another train (or --resume) there is
    refused; a lock left by a process that is gone is taken over; the lock goes when the run ends."""
    import socket
    import subprocess
    import sys

    from agrinav.perception.train import RUN_LOCK, TrainInputError

    out = tmp_path / "run"
    out.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / RUN_LOCK).write_text(f"{sleeper.pid} {socket.gethostname()}\n")
        with pytest.raises(TrainInputError, match=f"another agrinav train \\(pid {sleeper.pid}"):
            train(tiny_cfg(epochs=1), out)
    finally:
        sleeper.kill()
        sleeper.wait()
    (out / RUN_LOCK).write_text(f"{sleeper.pid} {socket.gethostname()}\n")  # that process is gone now
    train(tiny_cfg(epochs=1), out)
    assert (out / "model.pt").is_file() and not (out / RUN_LOCK).exists()


def test_a_run_refused_before_it_wrote_anything_leaves_no_empty_folder(tmp_path):
    from agrinav.perception.train import TrainInputError

    bad = {"train": ["voc:/no/such/folder"]}
    with pytest.raises(TrainInputError, match="no such VOC folder"):
        train(tiny_cfg(epochs=1, data=bad), tmp_path / "new")
    assert not (tmp_path / "new").exists()
    (tmp_path / "kept").mkdir()  # a folder the user made stays
    with pytest.raises(TrainInputError, match="no such VOC folder"):
        train(tiny_cfg(epochs=1, data=bad), tmp_path / "kept")
    assert (tmp_path / "kept").is_dir()


def test_val_group_keeps_near_duplicate_frames_on_one_side(tmp_path):
    """data.val_group near-duplicates: a held-out validation split never scores a frame whose twin was
    trained on; without it, some twins straddle the split."""
    from agrinav.perception.data import open_dataset, write_voc
    from agrinav.perception.data.check import dataset_hashes, near_pairs
    from agrinav.perception.train import prepare_data

    ds = open_dataset("synthetic:41:10:128")
    ds.samples = ds.samples + [type(s)(f"{s.image_id}_copy", None, ds.load_image(i).copy(), s.width, s.height,
                                       s.boxes, s.labels) for i, s in enumerate(ds.samples)]
    write_voc(ds, tmp_path / "voc")

    def straddling(group: str, seed: int) -> int:
        p = prepare_data(tiny_cfg(seed=seed, data={"train": [f"voc:{tmp_path / 'voc'}"], "val_fraction": 0.3,
                                                    "val_group": group, "augment_params": {"hue": 0.0}}))
        train_ids = {s.image_id for d in p.train_sets for s in d.samples}
        val_ids = {s.image_id for d in p.val_sets for s in d.samples}
        assert len(train_ids) + len(val_ids) == 20 and val_ids
        return sum(1 for s in ds.samples[:10] if (s.image_id in train_ids) != (f"{s.image_id}_copy" in train_ids))

    assert all(straddling("near-duplicates", seed) == 0 for seed in range(3))
    assert sum(straddling("none", seed) for seed in range(3)) > 0
    # the copies are the near-duplicates the grouping sees
    assert len(near_pairs(dataset_hashes(open_dataset(f"voc:{tmp_path / 'voc'}")))) >= 10
    with pytest.raises(ConfigError, match="val_group"):
        tiny_cfg(data={"val_group": "video"})


def test_val_group_too_coarse_for_a_validation_part_says_so(tmp_path, caplog):
    """One folder holds every image: grouping by folder leaves nothing to hold out, and the run says so."""
    import logging

    from agrinav.perception.data import open_dataset, write_voc
    from agrinav.perception.train import prepare_data

    write_voc(open_dataset("synthetic:41:6:96"), tmp_path / "voc")
    with caplog.at_level(logging.WARNING, logger="agrinav.perception.train"):
        p = prepare_data(tiny_cfg(data={"train": [f"voc:{tmp_path / 'voc'}"], "val_fraction": 0.3,
                                        "val_group": "folder", "augment_params": {"hue": 0.0}}))
    assert p.val_sets == [] and sum(len(d) for d in p.train_sets) == 6
    assert "too few groups" in caplog.text and "data.val_group folder" in caplog.text


def test_an_interrupted_train_says_how_to_resume(tmp_path, monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_train", interrupted)
    rc = cli.main(["train", "--config", str(write_tiny(tmp_path / "c.yaml")), "--out", str(tmp_path / "run")])
    assert rc == 130
    err = capsys.readouterr().err
    assert "interrupted; the last finished epoch is kept: continue with the same command and --resume" in err
    assert f"(--out {tmp_path / 'run'})" in err
