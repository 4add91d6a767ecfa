"""Bad input to ``agrinav train`` / ``eval`` / ``calibrate`` and the config and COCO readers behind them:
one line naming the key, file or option (exit 2), before the work; never a silent no-op or a model of
NaNs trained "successfully"."""

import json

import numpy as np
import pytest
from PIL import Image

from agrinav.config import ConfigError, load_yaml
from agrinav.perception import cli

torch = pytest.importorskip("torch")

from test_train import TINY, write_tiny  # noqa: E402

from agrinav.perception.train import load_config, train  # noqa: E402


def _train(tmp_path, *sets, out="o", resume=False):
    cfg = write_tiny(tmp_path / "c.yaml", epochs=1, max_iters_per_epoch=1)
    argv = ["train", "--config", str(cfg), "--out", str(tmp_path / out)]
    for s in sets:
        argv += ["--set", s]
    return cli.main(argv + (["--resume"] if resume else []))


@pytest.mark.parametrize("override, needle", [
    ("optim.lr=.inf", "optim.lr: must be a finite number"),
    ("optim.weight_decay=.inf", "optim.weight_decay: must be a finite number"),
    ("schedule.min_lr=.inf", "schedule.min_lr: must be a finite number"),
    ("schedule.min_lr=0.1", "schedule.min_lr: 0.1 is above optim.lr 0.002: the learning rate would rise"),
    ("data.weed_oversample=.inf", "data.weed_oversample: must be a finite number"),
    ("data.train_weights=[.inf]", "data.train_weights[0]: must be a finite number"),
    ("model.options=[1]", "model.options: expected a mapping"),
    ("data.augment_params=[1]", "data.augment_params: expected a mapping"),
    ("data.augment_params={hue: null}", "data.augment_params.hue: expected a number"),
    ("model.options={channels: 5}", "model.options: cannot build lightweight_ds"),
    ("model.options={head_norm: xx}", "model.options.head_norm:"),
    ("model.init=bundled", "model.init: bundled: its weights do not fit lightweight_ds"),
    ("model.input_size=32", "model.input_size: must be S or [h, w] with sides in 64..4096 px"),
])
def test_bad_training_values_are_refused_naming_the_key(tmp_path, capsys, override, needle):
    assert _train(tmp_path, override) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "o" / "model.pt").exists()


def test_model_options_are_checked_before_the_data_is_read(tmp_path, capsys, monkeypatch):
    import agrinav.perception.train as tr

    def no_data(*a, **k):
        raise AssertionError("the data was read before the model option was checked")

    monkeypatch.setattr(tr, "prepare_data", no_data)
    assert _train(tmp_path, "model.options={head_norm: xx}") == 2
    assert "model.options.head_norm" in capsys.readouterr().err


def test_an_init_of_another_architecture_is_refused_not_silently_skipped(tmp_path, capsys, tiny_model):
    assert _train(tmp_path, "model.name=retinanet", "model.options={}", f"model.init={tiny_model}",
                  "model.input_size=64") == 2
    assert "weights have no place in retinanet (another architecture)" in capsys.readouterr().err


def test_config_files_are_read_strictly(tmp_path):
    bad = tmp_path / "bin.yaml"
    bad.write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError, match="not a text \\(UTF-8\\) file"):
        load_yaml(bad)
    twice = tmp_path / "twice.yaml"
    twice.write_text("epochs: 1\nbatch_size: 2\nepochs: 2\n")
    with pytest.raises(ConfigError, match="key 'epochs' is given twice"):
        load_yaml(twice)
    with pytest.raises(ConfigError, match="is a directory"):
        load_yaml(tmp_path)
    from agrinav import config as cfglib
    from agrinav.perception.train import TrainConfig

    mixed = {**json.loads(json.dumps(TINY)), 1: "a", "foo": "b"}
    with pytest.raises(ConfigError, match="unknown key"):  # was a TypeError from sorting 1 with 'foo'
        cfglib.from_dict(TrainConfig, mixed)


def test_resume_refuses_a_checkpoint_that_does_not_fit(tmp_path, capsys, tiny_model):
    assert _train(tmp_path) == 0
    run = tmp_path / "o"
    for sets, needle in ((["epochs=2", "optim.name=sgd"], "was trained with optim.name=adam"),
                         (["model.options.head_channels=8"], "does not fit this config"),
                         # restored from the checkpoint, so a change would be silently ignored: refused, named
                         (["epochs=2"], "changes epochs (1 -> 2)"),
                         (["optim.lr=0.001"], "optim.lr (0.002 -> 0.001)"),
                         (["schedule.min_lr=0.0001"], "schedule.min_lr (0.0 -> 0.0001)"),
                         (["max_iters_per_epoch=2"], "steps per epoch (1 -> 2"),
                         (["model.input_size=64"], "input size (96 -> 64"),
                         # a scheduler state of another shape loaded without an error, and set a wrong rate
                         (["epochs=2", "schedule.warmup_iters=0"], "schedule.name=cosine with warm-up"),
                         (["epochs=2", "schedule.name=constant"], "schedule.name=cosine with warm-up")):
        assert _train(tmp_path, *sets, resume=True) == 2, sets
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err
    # the run has finished and written its model.pt: nothing to resume
    assert _train(tmp_path, resume=True) == 2
    assert "has finished (all 1 epochs ran; its model.pt is written): nothing to resume" in capsys.readouterr().err
    # killed after its last epoch, before model.pt was written: resumed to write it; and a key the run's
    # schedule (cosine) does not read may change: resumed with a warning
    (run / "model.pt").unlink()
    assert _train(tmp_path, "schedule.gamma=0.5", resume=True) == 0
    assert (run / "model.pt").is_file()
    capsys.readouterr()
    foreign = tmp_path / "f"
    foreign.mkdir()
    (foreign / "last.pt").write_bytes(tiny_model.read_bytes())  # a weights file, not a checkpoint
    assert _train(tmp_path, out="f", resume=True) == 2
    assert "not a training checkpoint" in capsys.readouterr().err
    assert run.joinpath("last.pt").is_file()


def test_outputs_that_cannot_be_written_are_refused_first(tmp_path, capsys, tiny_model):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert _train(tmp_path, out="afile") == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:0:2:96", "--out", str(afile),
                     "-q"]) == 2
    assert f"--out: {afile}: {afile} exists and is not a directory" in capsys.readouterr().err
    assert cli.main(["calibrate", "--model", str(tiny_model), "--data", "synthetic:0:2:96", "--out",
                     str(tmp_path)]) == 2
    assert "is a directory; give the weights file" in capsys.readouterr().err


def test_calibrate_names_a_head_without_batchnorm(tmp_path, capsys):
    from agrinav.perception.models import build_model, save_model

    m = build_model("lightweight_ds", input_size=96, channels=[8, 8, 16, 16, 32], convs_per_stage=1,
                    separable=False, fpn_channels=16, head_channels=16, head_convs=1, head_norm="gn")
    p = tmp_path / "gn.pt"
    save_model(m, p, {"input_size": 96})
    assert cli.main(["calibrate", "--model", str(p), "--data", "synthetic:0:2:96", "--out",
                     str(tmp_path / "c.pt")]) == 2
    err = capsys.readouterr().err
    assert "gn.pt: its head has no BatchNorm to calibrate" in err and "Traceback" not in err


def _coco(tmp_path, **edit):
    (tmp_path / "a.png").parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(tmp_path / "a.png")
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": 40, "height": 40}],
           "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [2, 2, 10, 10]},
                           {"id": 2, "image_id": 1, "category_id": 2, "bbox": [20, 20, 10, 10]}],
           "categories": [{"id": 1, "name": "rice"}, {"id": 2, "name": "weed"}]}
    doc.update(edit)
    p = tmp_path / "annotations.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("edit, needle", [
    ({"categories": [{"id": 1, "name": "rice"}, {"id": 1, "name": "weed"}]}, "category id 1 is given twice"),
    ({"categories": [5]}, "category without id/name: 5"),
    ({"agcontexts": 5}, "'agcontexts' must be a list"),
    ({"annotations": [{"id": 7, "image_id": 1, "category_id": 1, "bbox": [2, 2, 10, 10]},
                      {"id": 7, "image_id": 1, "category_id": 1, "bbox": [2, 2, 10, 10]}]},
     "annotation id 7 is given twice with the same box"),
    ({"images": [{"id": 1, "file_name": "a.png", "width": 40, "height": 40},
                 {"id": "1", "file_name": "a.png", "width": 40, "height": 40}]},
     "image id '1' reads as 1 of an earlier image once written as text"),
])
def test_coco_files_that_would_mislabel_or_double_count_are_refused(tmp_path, edit, needle):
    from agrinav.perception.data import DatasetError, open_dataset

    p = _coco(tmp_path, **edit)
    with pytest.raises(DatasetError, match=needle):
        open_dataset(f"coco:{p}")
    ok = open_dataset(f"coco:{_coco(tmp_path / 'ok')}")  # the same file without the fault reads
    assert sorted(ok.samples[0].labels.tolist()) == [1, 2]


def test_written_coco_reads_back(tmp_path):
    """write_coco's own ids are unique, so its files pass the new checks."""
    from agrinav.perception.data import open_dataset, write_coco

    ds = open_dataset("synthetic:0:3:64")
    write_coco(ds, tmp_path / "c")
    back = open_dataset(f"coco:{tmp_path / 'c'}")
    assert sum(len(s.labels) for s in back.samples) == sum(len(s.labels) for s in ds.samples)


def test_calibrate_takes_a_class_map_for_its_data(tmp_path, capsys, tiny_model):
    """calibrate read --data with no way to place a class name the readers do not know."""
    from test_train import _png, _xml

    root = tmp_path / "voc"
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    for i in range(2):
        _png(root / "images" / f"p{i}.png")
        _xml(root / "annotations" / f"p{i}.xml", f"p{i}.png", [("plant_A", (5, 5, 30, 30))])
    argv = ["calibrate", "--model", str(tiny_model), "--data", f"voc:{root}", "--out", str(tmp_path / "c.pt")]
    assert cli.main(argv) == 2
    assert "plant_A" in capsys.readouterr().err
    assert cli.main(argv + ["--class-map", "plant_A=rice"]) == 0
    assert "re-estimated on 2 images" in capsys.readouterr().out


def test_a_synthetic_spec_with_extra_fields_is_refused():
    from agrinav.perception.data import DatasetError, open_dataset

    with pytest.raises(DatasetError, match="1 field\\(s\\) too many"):
        open_dataset("synthetic:0:2:96:top:junk")


def test_yaml_merge_keys_and_string_numbers_still_work(tmp_path):
    """The duplicate-key check leaves YAML merge keys alone (a key given by ``<<`` may be set again), and
    an augmentation value YAML 1.1 reads as a string ("1e-2") is used converted, not as the string."""

    d = json.loads(json.dumps(TINY))
    rest = "\n".join(f"{k}: {json.dumps(v)}" for k, v in d.items() if k not in ("optim", "schedule"))
    p = tmp_path / "m.yaml"
    p.write_text(rest + "\noptim: &o {name: adam, lr: 0.002}\nschedule:\n  <<: {name: cosine, warmup_iters: 9}\n"
                 "  warmup_iters: 3\n")
    cfg = load_config(p)
    assert cfg.schedule.name == "cosine" and cfg.schedule.warmup_iters == 3 and cfg.optim.lr == 0.002
    q = tmp_path / "s.yaml"
    d["data"]["augment_params"] = {"hue": "1e-2"}
    q.write_text(json.dumps(d))
    assert load_config(q).data.augment_params == {"hue": 0.01}


def test_resume_ignores_a_moved_init(tmp_path, tiny_model):
    """A model.init file that has moved since the run started does not refuse a resume (the checkpoint
    holds the weights)."""
    import shutil

    init = tmp_path / "init.pt"
    shutil.copy(tiny_model, init)
    run = tmp_path / "o"
    cfg = load_config(write_tiny(tmp_path / "c.yaml", epochs=2, max_iters_per_epoch=1),
                      [f"model.init={init}", "model.input_size=96"])
    assert train(cfg, run, stop_after_epoch=1)["interrupted"]
    init.unlink()
    assert train(cfg, run, resume=True)["epochs_done"] == 2
    assert json.loads((run / "summary.json").read_text())["epochs_done"] == 2


def test_resume_with_more_epochs_is_refused_because_the_schedule_would_restart(tmp_path, capsys):
    """The checkpoint's cosine schedule was built for its own length: resumed with more epochs it would
    climb back to the full learning rate after the old end (a warm restart nobody asked for). Refused,
    with the way to train on named."""
    assert _train(tmp_path) == 0
    assert _train(tmp_path, "epochs=2", resume=True) == 2
    err = capsys.readouterr().err
    assert "epochs (1 -> 2)" in err and f"model.init={tmp_path / 'o' / 'model.pt'}" in err


def test_outputs_behind_a_dangling_link_or_a_file_are_refused(tmp_path, capsys, tiny_model):
    link = tmp_path / "gone"
    link.symlink_to(tmp_path / "nowhere")
    assert _train(tmp_path, out="gone") == 2
    assert "is a link to nothing" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert cli.main(["calibrate", "--model", str(tiny_model), "--data", "synthetic:0:2:96", "--out",
                     str(tmp_path / "afile" / "c.pt")]) == 2
    assert "afile exists and is not a directory" in capsys.readouterr().err


def test_a_reused_annotation_id_with_another_box_is_read(tmp_path):
    """Ids are not used by the reader: two different boxes sharing one (merged exports) both count."""
    from agrinav.perception.data import open_dataset

    p = _coco(tmp_path, annotations=[{"id": 7, "image_id": 1, "category_id": 1, "bbox": [2, 2, 10, 10]},
                                     {"id": 7, "image_id": 1, "category_id": 2, "bbox": [20, 20, 10, 10]}])
    assert sorted(open_dataset(f"coco:{p}").samples[0].labels.tolist()) == [1, 2]


def test_a_training_checkpoint_where_weights_are_needed_says_which_file_to_give(tmp_path):
    """The Python API's ``load_model`` reads weights files only; given a checkpoint it says which file to
    give (the commands read checkpoints too, through ``load_detector``)."""
    from agrinav.perception.models import ModelError, load_model

    assert _train(tmp_path) == 0
    with pytest.raises(ModelError) as e:
        load_model(tmp_path / "o" / "last.pt")
    assert "a training checkpoint (last.pt)? give its run's model.pt" in str(e.value) and "\x1b[" not in str(e.value)


def test_resume_compares_only_the_keys_the_checkpoint_restores():
    """An older checkpoint's config without a key is not refused over it, nor a key its schedule never
    reads; a key it restores is named with both values."""
    from agrinav.perception.train import _restored_diffs

    now = {"epochs": 3, "optim": {"lr": 0.002, "momentum": 0.9, "weight_decay": 1e-4},
           "schedule": {"name": "cosine", "min_lr": 0.0, "gamma": 0.1, "warmup_iters": 2, "warmup_factor": 0.001}}
    old = json.loads(json.dumps(now))
    del old["schedule"]["min_lr"]  # written before the key existed
    old["schedule"]["gamma"] = 0.5  # cosine never reads it
    assert _restored_diffs(old, now) == []
    old["optim"]["lr"] = 0.001
    old["schedule"]["warmup_iters"] = 5
    assert _restored_diffs(old, now) == ["optim.lr (0.001 -> 0.002)", "schedule.warmup_iters (5 -> 2)"]


def test_calibrate_reads_a_training_checkpoint_and_refuses_an_onnx_file(tmp_path, capsys):
    """``last.pt`` is a model argument everywhere (DETECTION.md), calibrate included; an .onnx file holds
    no weights to calibrate and is named as such (it used to print a pickle error and a last.pt hint)."""
    assert _train(tmp_path) == 0
    out = tmp_path / "cal.pt"
    assert cli.main(["calibrate", "--model", str(tmp_path / "o" / "last.pt"), "--data", "synthetic:0:2:96",
                     "--level-norms", "--out", str(out)]) == 0
    assert out.is_file() and "re-estimated on 2 images" in capsys.readouterr().out
    (tmp_path / "m.onnx").write_bytes(b"not used")
    assert cli.main(["calibrate", "--model", str(tmp_path / "m.onnx"), "--data", "synthetic:0:2:96",
                     "--out", str(tmp_path / "c2.pt")]) == 2
    assert "m.onnx is an ONNX file; calibrate needs the PyTorch weights" in capsys.readouterr().err
