"""A user's own dataset end to end: class maps from config and command line, the split command, and
recipes whose validation set belongs to their own training data."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from agrinav.config import ConfigError
from agrinav.perception.data import DatasetError, open_dataset, parse_class_map, read_voc
from agrinav.perception.data.__main__ import main as data_main
from agrinav.perception.train import load_config, open_checked, shipped_config, TrainInputError


def _voc(root: Path, items: dict, w=96, h=96) -> Path:
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for stem, objs in items.items():
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(root / "images" / f"{stem}.png")
        o = "".join(f"<object><name>{n}</name><bndbox><xmin>{b[0]}</xmin><ymin>{b[1]}</ymin><xmax>{b[2]}</xmax>"
                    f"<ymax>{b[3]}</ymax></bndbox></object>" for n, b in objs)
        (root / "annotations" / f"{stem}.xml").write_text(
            f"<annotation><filename>{stem}.png</filename><size><width>{w}</width><height>{h}</height>"
            f"<depth>3</depth></size>{o}</annotation>")
    return root


# ------------------------------------------------------------------------------------------ class maps


def test_parse_class_map_words_numbers_and_lists():
    assert parse_class_map({"a": "rice", "b": "Weed", "c": "ignore", "d": None, "e": 2, "f": 0, "g": "crop"}) == {
        "a": 1, "b": 2, "c": None, "d": None, "e": 2, "f": None, "g": 1}
    assert parse_class_map(["Echinochloa crus-galli=weed", "x=y=1"]) == {"Echinochloa crus-galli": 2, "x=y": 1}
    assert parse_class_map(None) == {} and parse_class_map([]) == {}


@pytest.mark.parametrize("bad, word", [(["tree"], "NAME=rice"), (["=weed"], "NAME=rice"), ({"x": "tree"}, "'x'"),
                                       ({"x": 3}, "'x'"), ({"x": True}, "'x'")])
def test_parse_class_map_refuses_bad_entries_naming_them(bad, word):
    with pytest.raises(DatasetError) as e:
        parse_class_map(bad, "--class-map")
    assert "--class-map" in str(e.value) and word in str(e.value)


def test_unknown_class_error_says_how_to_map_it(tmp_path):
    _voc(tmp_path, {"a": [("rice", (1, 1, 30, 30)), ("gravel_blob", (40, 40, 70, 70))]})
    with pytest.raises(DatasetError) as e:
        read_voc(tmp_path)
    assert "gravel_blob" in str(e.value) and "--class-map gravel_blob=" in str(e.value)
    assert "data.class_map" in str(e.value)


def test_train_config_class_map_reaches_the_reader(tmp_path):
    from agrinav.perception.train import prepare_data

    for k in range(2):
        _voc(tmp_path / f"d{k}", {"a": [("my crop", (1, 1, 30, 30)), ("stone", (40, 40, 70, 70)),
                                        ("my weed", (5, 50, 30, 90))]})
    sets = f"[voc:{tmp_path / 'd0'}]"
    cfg = load_config(None, [f"data.train={sets}", f"data.val=[voc:{tmp_path / 'd1'}]",
                             "data.class_map={my crop: rice, my weed: weed, stone: ignore}"])
    prepared = prepare_data(cfg)
    for ds in (prepared.train_sets[0], prepared.val_sets[0]):  # train and val sets both read through the map
        assert sorted(ds[0].labels.tolist()) == [1, 2]
        assert ds.report.counts["ignored_class"] == 1
    with pytest.raises(TrainInputError):  # without the map the unknown names are bad input
        prepare_data(load_config(None, [f"data.train={sets}"]))
    with pytest.raises(TrainInputError):
        open_checked(f"voc:{tmp_path / 'd0'}", False)


@pytest.mark.parametrize("value, word", [("{x: tree}", "'x'"), ("5", "mapping"), ("stone=ignore", "mapping")])
def test_train_config_refuses_a_bad_class_map_naming_the_key(value, word):
    with pytest.raises(ConfigError) as e:
        load_config(None, [f"data.class_map={value}"])
    assert e.value.key == "data.class_map" and word in str(e.value)


def test_eval_command_takes_class_map(tmp_path, capsys):
    from agrinav.perception import cli

    _voc(tmp_path / "d", {"a": [("my crop", (1, 1, 40, 40))], "b": [("my weed", (10, 10, 50, 60))]})
    args = ["eval", "--model", "bundled", "--dataset", f"voc:{tmp_path / 'd'}", "--out", str(tmp_path / "e"), "-q"]
    assert cli.main(args) == 2
    assert "my crop" in capsys.readouterr().err
    assert cli.main(args + ["--class-map", "my crop=rice", "--class-map", "my weed=weed"]) == 0
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert m["num_images"] == 2
    assert m["per_class"]["rice"]["num_gt"] == 1 and m["per_class"]["weed"]["num_gt"] == 1
    assert cli.main(args + ["--class-map", "my crop=tree"]) == 2
    assert "my crop" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ split


def test_split_command_writes_disjoint_stratified_parts(tmp_path, capsys):
    items = {f"r{i}": [("rice", (1, 1, 30, 30))] for i in range(10)}
    items.update({f"w{i}": [("weed", (1, 1, 30, 30))] for i in range(10)})
    _voc(tmp_path / "src", items)
    out = tmp_path / "split"
    assert data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(out), "--seed", "3"]) == 0
    parts = {n: {s.image_id for s in open_dataset(f"voc:{out / n}")} for n in ("train", "val", "test")}
    assert [len(parts[n]) for n in ("train", "val", "test")] == [16, 2, 2]
    assert set().union(*parts.values()) == set(items) and sum(len(p) for p in parts.values()) == 20
    for n in ("val", "test"):  # stratified: one rice-only and one weed-only image each
        assert sorted(x[0] for x in parts[n]) == ["r", "w"]
    doc = json.loads((out / "split.json").read_text())
    assert doc["seed"] == 3 and doc["counts"] == {"train": 16, "val": 2, "test": 2}
    assert {k for k, v in doc["images"].items() if v == "test"} == parts["test"]
    assert (out / "stats.md").is_file() and "wrote train/ (16 images)" in capsys.readouterr().out
    # the same seed gives the same split; an existing destination is refused, naming it
    assert data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "again"), "--seed", "3"]) == 0
    assert json.loads((tmp_path / "again" / "split.json").read_text())["images"] == doc["images"]
    with pytest.raises(SystemExit):
        data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(out)])
    assert "train already exists" in capsys.readouterr().err


def test_split_command_class_map_two_parts_and_bad_input(tmp_path, capsys):
    _voc(tmp_path / "src", {f"a{i}": [("my crop", (1, 1, 30, 30))] for i in range(5)})
    assert data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "x")]) == 2
    assert "my crop" in capsys.readouterr().err
    assert data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "y"), "--fractions", "0.6,0.4",
                      "--class-map", "my crop=rice", "--format", "coco"]) == 0
    assert [len(open_dataset(f"coco:{tmp_path / 'y' / n}")) for n in ("train", "val")] == [3, 2]
    assert not (tmp_path / "y" / "test").exists()
    for bad in ("0.5,0.6,0.1", "a,b", "1.0"):
        capsys.readouterr()
        with pytest.raises(SystemExit):
            data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "z"), "--fractions", bad,
                       "--class-map", "my crop=rice"])
        assert "--fractions" in capsys.readouterr().err


def test_split_refuses_empty_parts_bad_destinations_and_shared_ids(tmp_path, capsys):
    items = {f"r{i}": [("rice", (1, 1, 30, 30))] for i in range(5)}
    items.update({f"w{i}": [("weed", (1, 1, 30, 30))] for i in range(5)})
    _voc(tmp_path / "src", items)
    # 5 + 5 images: 10 % of each class-presence group rounds to nothing for test
    assert data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "o")]) == 2
    assert "test part would be empty" in capsys.readouterr().err
    assert not (tmp_path / "o" / "train").exists()  # nothing half-written blocks a rerun
    assert data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "o"),
                      "--fractions", "0.6,0.2,0.2"]) == 0
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["split.json", "stats.json", "stats.md", "test",
                                                                   "train", "val"]
    (tmp_path / "file").write_text("x")
    for argv in (["--fractions", "nan,0.5,0.5"], ["--out", str(tmp_path / "file")]):
        with pytest.raises(SystemExit):
            data_main(["split", f"voc:{tmp_path / 'src'}", "--out", str(tmp_path / "p"), *argv])
    # COCO image ids are unique: a repeated one would merge two images' boxes
    coco = tmp_path / "coco"
    (coco / "a").mkdir(parents=True)
    (coco / "b").mkdir()
    for d in ("a", "b"):
        Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(coco / d / "img0.png")
    (coco / "annotations.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "a/img0.png", "width": 40, "height": 40},
                   {"id": 1, "file_name": "b/img0.png", "width": 40, "height": 40}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 20, 20]}],
        "categories": [{"id": 1, "name": "rice"}]}))
    with pytest.raises(DatasetError) as e:
        open_dataset(f"coco:{coco}")
    assert "annotations.json" in str(e.value) and "image id 1" in str(e.value)


# ------------------------------------------------------------------------------------------ recipes


def test_own_training_data_drops_the_recipes_validation_set():
    base = load_config(shipped_config("train_lightweight"))
    assert base.data.val == ["synthetic:1:100"]  # the recipe validates on its own synthetic set
    own = load_config(shipped_config("train_lightweight"), ["data.train=[voc:/data/rice]"])
    assert own.data.val == [] and own.data.val_fraction == 0.1  # hold out 10 % of the user's data instead
    both = load_config(shipped_config("train_lightweight"), ["data.train=[voc:/data/rice]",
                                                             "data.val=[voc:/data/rice_val]"])
    assert both.data.val == ["voc:/data/rice_val"]
    bundled = load_config(shipped_config("train_bundled"), ["data.train=[voc:/data/rice]"])
    assert bundled.data.train_weights == []  # the recipe's per-set weights belonged to its own sets
    assert load_config(shipped_config("train_lightweight"), ["epochs=2"]).data.val == ["synthetic:1:100"]
