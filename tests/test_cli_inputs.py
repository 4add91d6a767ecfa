"""Bad values on the detection and data command lines: one line naming the option, never a traceback;
16-bit images; skipping unreadable images in ``detect``; shipped recipes by name; ``train --class-map``."""

import json
import logging
import re

import numpy as np
import pytest
from PIL import Image

from agrinav.config import ConfigError
from agrinav.perception import cli
from agrinav.perception.data import DatasetError, open_dataset
from agrinav.perception.data.__main__ import main as data_main
from agrinav.perception.data.sample import read_image_rgb


@pytest.mark.parametrize("argv, needle", [
    (["eval", "--model", "bundled", "--dataset", "synthetic:1:1", "--out", "o", "--size", "0"], "--size: must be >= 32"),
    (["eval", "--model", "bundled", "--dataset", "synthetic:1:1", "--out", "o", "--size", "7"], "--size: must be >= 32"),
    (["eval", "--model", "bundled", "--dataset", "synthetic:1:1", "--out", "o", "--batch-size", "0"],
     "--batch-size: must be >= 1"),
    (["eval", "--model", "bundled", "--dataset", "synthetic:1:1", "--out", "o", "--score-threshold", "1.5"],
     "--score-threshold: must be in [0, 1]"),
    (["detect", "x.png", "--score-threshold", "-1"], "--score-threshold: must be in [0, 1]"),
    (["export", "--model", "bundled", "--size", "0"], "--size: must be >= 32"),
])
def test_bad_numeric_options_are_refused_with_the_option_named(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


@pytest.mark.parametrize("argv, needle", [
    (["stats", "synthetic:1:2", "--split", "a,b"], "--split 'a,b': give comma-separated numbers"),
    (["stats", "synthetic:1:2", "--split", "0.5,0.2"], "sum to 1"),
    (["synth", "1", "0", "--out", "x"], "COUNT must be >= 1"),
    (["synth", "1", "2", "--out", "x", "--size", "16"], "--size must be >= 32"),
])
def test_data_commands_refuse_bad_values_in_one_line(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        data_main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_agrinav_data_runs_the_data_commands_under_its_own_name(tmp_path, capsys):
    """``agrinav data COMMAND`` is ``python -m agrinav.perception.data COMMAND``, named as such in its
    help and errors."""
    from agrinav import cli as main_cli

    assert main_cli.main(["data", "synth", "3", "2", "--out", str(tmp_path / "s"), "--size", "64"]) == 0
    assert len(open_dataset(f"voc:{tmp_path / 's'}")) == 2
    assert main_cli.main(["data", "stats", f"voc:{tmp_path / 's'}"]) == 0
    assert "| Split | Images |" in capsys.readouterr().out
    assert main_cli.main(["data", "stats", f"voc:{tmp_path / 'none'}"]) == 2
    assert "agrinav data stats: error:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main_cli.main(["data", "split", "--help"])
    assert e.value.code == 0 and "usage: agrinav data split" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main_cli.main(["data", "--help"])
    out = capsys.readouterr().out
    assert "agrinav data COMMAND" in out and "consolidate SRC" in out and "python -m" not in out


def test_sixteen_bit_images_are_scaled_not_clipped_to_white(tmp_path):
    ramp = (np.arange(64 * 32, dtype=np.uint32).reshape(32, 64) * 32).astype(np.uint16)  # 0 .. 65504
    p = tmp_path / "grey16.png"
    Image.fromarray(ramp).save(p)
    with Image.open(p) as im:
        assert im.mode.startswith("I")  # PIL reads it as 16/32-bit grey
    rgb = read_image_rgb(p)
    assert rgb.shape == (32, 64, 3) and rgb.dtype == np.uint8
    assert rgb.min() == 0 and rgb.max() == 255
    np.testing.assert_allclose(rgb[..., 0].astype(float), ramp / 257.0, atol=0.51)
    from agrinav.perception.detect import read_image

    np.testing.assert_array_equal(read_image(p), rgb)  # detect reads images the same way
    plain = tmp_path / "rgb.png"
    Image.fromarray(np.full((4, 4, 3), 77, np.uint8)).save(plain)
    assert int(read_image_rgb(plain).max()) == 77  # 8-bit RGB unchanged


def test_detect_skip_bad_leaves_out_unreadable_images_and_lists_them(tiny_model, tmp_path, capsys):
    good = tmp_path / "good.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 48, 3), dtype=np.uint8)).save(good)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    out = tmp_path / "d"
    assert cli.main(["detect", str(good), str(bad), "--model", str(tiny_model), "--out", str(out)]) == 2
    assert "bad.png" in capsys.readouterr().err and not out.exists()  # nothing written without --skip-bad
    assert cli.main(["detect", str(good), str(bad), "--model", str(tiny_model), "--out", str(out), "--skip-bad"]) == 0
    printed = capsys.readouterr().out
    assert "skipped 1 unreadable images" in printed
    skipped = json.loads((out / "skipped.json").read_text())
    assert [s["image"] for s in skipped] == [str(bad)] and skipped[0]["problem"].startswith("cannot decode")  # the file once, in "image"
    assert [d["image"] for d in json.loads((out / "detections.json").read_text())] == [str(good)]
    assert cli.main(["detect", str(bad), "--model", str(tiny_model), "--out", str(tmp_path / "e"), "--skip-bad"]) == 2
    assert "none of the 1 images could be read" in capsys.readouterr().err


def test_train_names_a_shipped_recipe_and_takes_class_maps():
    from agrinav.perception.data.sample import parse_class_map
    from agrinav.perception.train import load_config

    path = cli._config_path("train_lightweight")
    assert path.endswith("configs/train_lightweight.yaml")
    assert cli._config_path("train_lightweight.yaml") == path
    with pytest.raises(ConfigError, match="no_such_recipe: no such file, nor a shipped recipe.*train_weeddet"):
        cli._config_path("no_such_recipe")
    assert cli._config_path("runs/x/config.yaml") == "runs/x/config.yaml"  # a path: the loader names it
    args = cli.build_parser().parse_args(["train", "--config", "train_lightweight", "--class-map", "stone=ignore",
                                          "--class-map", "Echinochloa crus-galli=weed"])
    assert args.class_map == ["stone=ignore", "Echinochloa crus-galli=weed"]
    over = cli._class_map_override(args.class_map)
    assert over == {"stone": "ignore", "Echinochloa crus-galli": "weed"}
    cfg = load_config(path)
    cfg.data.class_map = {**cfg.data.class_map, **over}
    cfg.data.validate()
    assert parse_class_map(cfg.data.class_map) == {"stone": None, "Echinochloa crus-galli": 2}
    with pytest.raises(DatasetError, match="--class-map"):
        cli._class_map_override(["stone=maybe"])


def test_cwfid_spec_names_a_bad_split_and_uses_the_data_dir(tmp_path, monkeypatch):
    root = tmp_path / "cwfid"
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    with pytest.raises(DatasetError, match="unknown CWFID split 'tset'"):
        open_dataset(f"cwfid:{root}:tset")
    monkeypatch.delenv("AGRINAV_DATA_DIR", raising=False)
    with pytest.raises(DatasetError, match="AGRINAV_DATA_DIR is not set"):
        open_dataset("cwfid::test")
    monkeypatch.setenv("AGRINAV_DATA_DIR", str(tmp_path / "elsewhere"))
    with pytest.raises(DatasetError, match="elsewhere/cwfid"):  # the default location, named in the error
        open_dataset("cwfid::test")


def test_eval_warns_when_no_ground_truth_is_left(tiny_model, tmp_path, caplog):
    root = tmp_path / "voc"
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(root / "images" / "a.png")
    (root / "annotations" / "a.xml").write_text(
        "<annotation><filename>a.png</filename><size><width>64</width><height>64</height><depth>3</depth></size>"
        "<object><name>weed</name><bndbox><xmin>5</xmin><ymin>5</ymin><xmax>5.5</xmax><ymax>30</ymax></bndbox>"
        "</object></annotation>")
    with caplog.at_level(logging.WARNING, logger="agrinav.perception.evaluate"):
        assert cli.main(["eval", "--model", str(tiny_model), "--dataset", f"voc:{root}", "--out",
                         str(tmp_path / "o"), "-q"]) == 0
    assert any("no ground-truth box is left" in r.getMessage() and "degenerate_box=1" in r.getMessage()
               for r in caplog.records)


@pytest.mark.parametrize("cmd", ["consolidate", "stats", "split", "synth", "measure"])
def test_agrinav_data_help_explains_every_option_in_the_commands_words(cmd, capsys):
    """Each data command's --help says what it does and what each option means, under the name the
    user typed (no docstring markup, no ``python -m``), and shows an example."""
    from agrinav import cli as main_cli

    with pytest.raises(SystemExit) as e:
        main_cli.main(["data", cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: agrinav data {cmd}" in out
    assert "python -m" not in out and "``" not in out
    lines = out.split("options:", 1)[1].splitlines()
    flags = [i for i, ln in enumerate(lines) if ln.startswith("  -")]
    assert flags
    for i in flags:  # argparse puts an option's help on its line or, indented, on the next one
        inline = re.search(r"\S {2,}\S", lines[i].strip())
        below = i + 1 < len(lines) and lines[i + 1].startswith(" " * 8) and not lines[i + 1].strip().startswith("-")
        assert inline or below, f"{cmd}: no help for {lines[i].strip()}"
    if cmd != "measure":
        assert f"Example: agrinav data {cmd}" in out.replace("\n", " ")


def test_agrinav_data_consolidate_links_folder_files_with_link(tmp_path):
    from agrinav import cli as main_cli
    from agrinav.perception.data import generate, write_voc

    write_voc(generate(4, 2, 64), tmp_path / "src")
    assert main_cli.main(["data", "consolidate", str(tmp_path / "src"), "--out", str(tmp_path / "linked"),
                          "--link"]) == 0
    assert main_cli.main(["data", "consolidate", str(tmp_path / "src"), "--out", str(tmp_path / "copied")]) == 0
    linked = sorted((tmp_path / "linked" / "images").iterdir())
    copied = sorted((tmp_path / "copied" / "images").iterdir())
    assert len(linked) == len(copied) == 2
    assert all(p.is_symlink() for p in linked) and not any(p.is_symlink() for p in copied)
    assert len(open_dataset(f"voc:{tmp_path / 'linked'}")) == 2


def test_agrinav_data_consolidate_maps_classes_and_fails_its_check_on_stderr(tmp_path, capsys):
    from agrinav import cli as main_cli

    src = tmp_path / "src"
    src.mkdir()
    Image.fromarray(np.zeros((40, 50, 3), np.uint8)).save(src / "a.png")
    (src / "a.xml").write_text("<annotation><filename>a.png</filename><size><width>50</width><height>40</height>"
                               "</size><object><name>stone</name><bndbox><xmin>1</xmin><ymin>1</ymin><xmax>9</xmax>"
                               "<ymax>9</ymax></bndbox></object><object><name>rice</name><bndbox><xmin>2</xmin>"
                               "<ymin>2</ymin><xmax>20</xmax><ymax>20</ymax></bndbox></object></annotation>")
    assert main_cli.main(["data", "consolidate", str(src), "--out", str(tmp_path / "c1")]) == 2
    err = capsys.readouterr().err
    assert "agrinav data consolidate: error:" in err and "unknown class name 'stone'" in err
    assert main_cli.main(["data", "consolidate", str(src), "--out", str(tmp_path / "c2"),
                          "--class-map", "stone=ignore"]) == 0
    assert "stage 2: 1 samples; ignored_class=1" in capsys.readouterr().out


def test_detection_commands_log_at_info_unless_log_level_says_otherwise(tmp_path, capsys):
    """``agrinav detect`` shows its INFO lines by default; ``agrinav --log-level warning detect`` does not."""
    from agrinav import cli as main_cli

    (tmp_path / "imgs").mkdir()
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "imgs" / "a.png")
    root = logging.getLogger()
    saved = (root.level, list(root.handlers), logging.getLogger("agrinav.perception").level)
    try:
        for argv, shown in ((["detect"], True), (["--log-level", "warning", "detect"], False)):
            out = tmp_path / f"o{int(shown)}"
            assert main_cli.main(argv + [str(tmp_path / "imgs"), "--out", str(out), "-q"]) == 0
            assert ("INFO agrinav.perception.detect" in capsys.readouterr().err) == shown
    finally:
        root.setLevel(saved[0])
        root.handlers[:] = saved[1]
        logging.getLogger("agrinav.perception").setLevel(saved[2])


def test_the_train_summary_line_rounds_and_says_how_model_pt_was_chosen(tmp_path, capsys):
    base = ["train", "--config", "train_lightweight", "--set", "data.train=[synthetic:0:6:64]", "--set",
            "data.val=[synthetic:1:3:64]", "--set", "model.input_size=64", "--set", "threads=1", "--set",
            "progress=false", "--set", "epochs=1"]
    assert cli.main(base + ["--set", "eval.map=false", "--out", str(tmp_path / "a")]) == 0
    assert "(the last epoch: no val_map50 was measured to choose by)" in capsys.readouterr().out
    assert cli.main(base + ["--set", "eval.select=val_loss", "--out", str(tmp_path / "b")]) == 0
    assert re.search(r"\(best epoch 1, val_loss \d+\.\d{4}\)$", capsys.readouterr().out.strip())
