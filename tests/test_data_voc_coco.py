"""VOC / COCO / CWFID readers, writers, bad input, splits and statistics."""

import json
import os
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from agrinav.perception.data import (DatasetError, DetectionDataset, ReadParams, Sample, consolidate, cwfid_split,
                                     default_label, open_dataset, read_coco, read_cwfid, read_voc, split_dataset,
                                     stats_table, write_coco, write_voc)
from agrinav.perception.data.stats import save_stats


def _xml(filename, w, h, objects, size=True):
    objs = "".join(
        f"<object><name>{n}</name><bndbox><xmin>{b[0]}</xmin><ymin>{b[1]}</ymin>"
        f"<xmax>{b[2]}</xmax><ymax>{b[3]}</ymax></bndbox></object>" for n, b in objects)
    sz = f"<size><width>{w}</width><height>{h}</height><depth>3</depth></size>" if size else ""
    return f"<annotation><filename>{filename}</filename>{sz}{objs}</annotation>"


def _make_voc(root: Path, items: dict, w=100, h=80, layout="consolidated"):
    """items: stem -> list of (name, box). Writes images/ + annotations/ (or a flat folder)."""
    img_dir = root / "images" if layout == "consolidated" else root
    ann_dir = root / "annotations" if layout == "consolidated" else root
    img_dir.mkdir(parents=True, exist_ok=True)
    ann_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for stem, objs in items.items():
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(img_dir / f"{stem}.png")
        (ann_dir / f"{stem}.xml").write_text(_xml(f"{stem}.png", w, h, objs))
    return root


def test_parse_floats_degenerate_and_clip_rules(tmp_path):
    _make_voc(tmp_path, {
        "a": [("rice", (10.5, 20.25, 30.75, 40.0)), ("weed", (5, 5, 6, 50)), ("Rice", (-5, 10, 50, 60))],
        "b": [("weed", (1, 1, 1.9, 2))],  # only a degenerate box: image excluded
    })
    ds = read_voc(tmp_path)
    assert len(ds) == 1
    s = ds[0]
    assert s.boxes.dtype == np.float32 and s.labels.tolist() == [1, 1]
    assert s.boxes.tolist() == [[10.5, 20.25, 30.75, 40.0], [0.0, 10.0, 50.0, 60.0]]
    c = ds.report.counts
    assert c["degenerate_box"] == 2 and c["clipped_box"] == 1 and c["no_valid_box"] == 1
    assert any(f.endswith("b.xml") and r == "no_valid_box" for f, r, _ in ds.report.entries)
    keep = read_voc(tmp_path, params=ReadParams(keep_empty=True))
    assert len(keep) == 2


def test_box_outside_image_is_bad_input(tmp_path):
    _make_voc(tmp_path, {"ok": [("rice", (1, 1, 20, 20))], "bad": [("weed", (120, 10, 150, 30))]})
    with pytest.raises(DatasetError) as e:
        read_voc(tmp_path)
    assert "bad.xml" in str(e.value) and "outside" in e.value.problem
    ds = read_voc(tmp_path, skip_bad=True)
    assert [s.image_id for s in ds] == ["ok"]
    assert len(ds.skipped) == 1 and ds.skipped[0][0].endswith("bad.xml") and "outside" in ds.skipped[0][1]
    assert ds.report.counts["skipped_bad"] == 1


def test_unknown_class_error_class_map_and_skip(tmp_path):
    _make_voc(tmp_path, {"x": [("rice", (1, 1, 20, 20)), ("tractor_tyre", (30, 30, 60, 60))],
                         "y": [("weed", (1, 1, 20, 20))]})
    with pytest.raises(DatasetError) as e:
        read_voc(tmp_path)
    assert "x.xml" in str(e.value) and "tractor_tyre" in str(e.value)
    ds = read_voc(tmp_path, class_map={"tractor_tyre": 2})
    assert sorted(ds[0].labels.tolist()) == [1, 2]
    ds = read_voc(tmp_path, class_map={"Tractor Tyre": None})  # ignore on purpose (normalised match)
    assert ds.report.counts["ignored_class"] == 1 and ds[0].labels.tolist() == [1]
    ds = read_voc(tmp_path, skip_bad=True)
    assert [s.image_id for s in ds] == ["y"] and "tractor_tyre" in ds.skipped[0][1]


@pytest.mark.parametrize("name,label", [("rice", 1), ("Rice", 1), ("crop", 1), ("crop: oryza sativa", 1),
                                        ("weed", 2), ("Weed", 2), ("Echinochloa crus-galli", 2),
                                        ("monochoria_vaginalis", 2), ("Cyperus difformis", 2), ("sedge", 2),
                                        ("weed: unspecified", 2), ("tractor", None)])
def test_default_class_mapping(name, label):
    assert default_label(name) == label


def test_missing_fields(tmp_path):
    _make_voc(tmp_path, {"a": [("rice", (1, 1, 20, 20))]})
    (tmp_path / "annotations" / "a.xml").write_text(
        "<annotation><filename>a.png</filename><size><width>100</width><height>80</height></size>"
        "<object><name>rice</name><bndbox><xmin>1</xmin><ymin>1</ymin><xmax>20</xmax></bndbox></object>"
        "</annotation>")
    with pytest.raises(DatasetError) as e:
        read_voc(tmp_path)
    assert "a.xml" in str(e.value) and "<ymax>" in e.value.problem
    (tmp_path / "annotations" / "a.xml").write_text(
        "<annotation><object><name>rice</name></object></annotation>")
    with pytest.raises(DatasetError, match="bndbox"):
        read_voc(tmp_path)
    (tmp_path / "annotations" / "a.xml").write_text("<annotation><object>")
    with pytest.raises(DatasetError, match="does not parse"):
        read_voc(tmp_path)
    # a missing <size> is filled from the image header, and reported
    (tmp_path / "annotations" / "a.xml").write_text(_xml("a.png", 0, 0, [("rice", (1, 1, 20, 20))], size=False))
    ds = read_voc(tmp_path)
    assert (ds[0].width, ds[0].height) == (100, 80) and ds.report.counts["size_from_image"] == 1


def test_corrupt_and_truncated_images(tmp_path):
    _make_voc(tmp_path, {"good": [("rice", (1, 1, 20, 20))], "junk": [("weed", (1, 1, 20, 20))]})
    (tmp_path / "images" / "junk.png").write_bytes(b"this is not a png")
    with pytest.raises(DatasetError) as e:
        read_voc(tmp_path)
    assert "junk.png" in str(e.value) and "corrupt" in e.value.problem
    ds = read_voc(tmp_path, skip_bad=True)
    assert len(ds) == 1 and ds.skipped[0][0].endswith("junk.png")
    # truncated after the header: indexing passes, loading names the file
    data = (tmp_path / "images" / "good.png").read_bytes()
    (tmp_path / "images" / "good.png").write_bytes(data[: len(data) // 3])
    ds = read_voc(tmp_path, skip_bad=True)
    with pytest.raises(DatasetError) as e:
        ds.load_image(0)
    assert "good.png" in str(e.value)


def test_size_mismatch_is_bad_input(tmp_path):
    _make_voc(tmp_path, {"a": [("rice", (1, 1, 20, 20))]})
    (tmp_path / "annotations" / "a.xml").write_text(_xml("a.png", 640, 480, [("rice", (1, 1, 20, 20))]))
    with pytest.raises(DatasetError, match="640x480"):
        read_voc(tmp_path)


def test_empty_dataset(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "annotations").mkdir()
    with pytest.raises(DatasetError, match="no usable samples"):
        read_voc(tmp_path)
    _make_voc(tmp_path, {"only": [("weed", (500, 500, 600, 600))]})
    with pytest.raises(DatasetError, match="no usable samples"):
        read_voc(tmp_path, skip_bad=True)
    with pytest.raises(DatasetError):
        open_dataset("synthetic:1:0:64")


def test_consolidate_archives_and_folders(tmp_path):
    src = _make_voc(tmp_path / "src1", {"a": [("rice", (1, 1, 20, 20))], "b": [("weed", (2, 2, 30, 30))]},
                    layout="flat")
    (src / "lonely.jpg").write_bytes((src / "a.png").read_bytes())
    (src / "orphan.xml").write_text(_xml("orphan.png", 100, 80, [("rice", (1, 1, 5, 5))]))
    z = tmp_path / "export.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in sorted(src.iterdir()):
            zf.write(f, f"train/{f.name}")
    src2 = _make_voc(tmp_path / "src2", {"c": [("rice", (3, 3, 40, 40))]})
    t = tmp_path / "more.tar.gz"
    with tarfile.open(t, "w:gz") as tf:
        tf.add(src2, arcname="valid")
    rep = consolidate([z, t, tmp_path / "src2"], tmp_path / "flat")
    assert rep.matched == 3
    assert [Path(p).name for p in rep.unmatched_images] == ["lonely.jpg"]
    assert [Path(p).name for p in rep.unmatched_annotations] == ["orphan.xml"]
    assert len(rep.duplicates) == 2  # c.png / c.xml seen in both the tar and the folder
    assert sorted(p.name for p in (tmp_path / "flat" / "images").iterdir()) == ["a.png", "b.png", "c.png"]
    assert json.loads((tmp_path / "flat" / "consolidate_report.json").read_text())["matched"] == 3
    ds = open_dataset(f"voc:{tmp_path / 'flat'}")
    assert sorted(s.image_id for s in ds) == ["a", "b", "c"]
    # reading straight from an archive consolidates it first; unmatched files are reported
    dz = read_voc(z)
    assert len(dz) == 2 and dz.report.counts["unmatched_image"] == 1 and dz.report.counts["unmatched_annotation"] == 1
    with pytest.raises(DatasetError):
        consolidate([tmp_path / "nope.txt"], tmp_path / "x")


def _small_dataset():
    rng = np.random.default_rng(1)
    samples = []
    for i in range(4):
        img = rng.integers(0, 255, (60, 90, 3), dtype=np.uint8)
        boxes = np.array([[10.5, 20.0, 30.25, 40.0], [50, 5, 89, 59.5]], np.float32)[: 1 + i % 2]
        labels = np.array([1, 2])[: 1 + i % 2]
        samples.append(Sample(f"s{i}", None, img, 90, 60, boxes, labels,
                              meta={"source": "test", "crop": "rice", "growth_stage": "tillering",
                                    "camera_height_m": 1.2, "camera_angle_deg": 60.0, "lighting": "overcast"}))
    return DetectionDataset(samples, name="small")


def test_write_voc_round_trip(tmp_path):
    ds = _small_dataset()
    write_voc(ds, tmp_path / "voc")
    back = read_voc(tmp_path / "voc")
    assert [s.image_id for s in back] == [s.image_id for s in ds]
    for a, b in zip(ds, back):
        assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.labels, b.labels)
        assert b.meta["lighting"] == "overcast"
        assert np.array_equal(back.load_image(int(a.image_id[1:])), a.image)


def test_coco_round_trip_and_bbox_convention(tmp_path):
    ds = _small_dataset()
    path = write_coco(ds, tmp_path / "coco" / "annotations.json")
    data = json.loads(path.read_text())
    assert [c["name"] for c in data["categories"]] == ["rice", "weed"]
    first = data["annotations"][0]
    assert first["bbox"] == [10.5, 20.0, 19.75, 20.0] and first["area"] == pytest.approx(19.75 * 20.0)
    ag = data["agcontexts"][data["images"][0]["agcontext_id"]]
    assert ag["camera_height"] == 1200 and ag["crop_type"] == "rice"
    back = open_dataset(f"coco:{tmp_path / 'coco'}")  # folder form
    for a, b in zip(ds, back):
        assert a.image_id == b.image_id
        assert np.allclose(a.boxes, b.boxes) and np.array_equal(a.labels, b.labels)
        assert b.meta["camera_angle_deg"] == 60.0 and b.meta["growth_stage"] == "tillering"


def test_read_weedcoco_context_and_categories(tmp_path):
    Image.fromarray(np.zeros((50, 80, 3), np.uint8)).save(tmp_path / "im1.jpg")
    data = {
        "images": [{"id": 7, "file_name": "im1.jpg", "width": 80, "height": 50, "agcontext_id": 0}],
        "annotations": [{"id": 1, "image_id": 7, "category_id": 0, "bbox": [10, 10, 20, 5]},
                        {"id": 2, "image_id": 7, "category_id": 1, "bbox": [40, 5, 30, 40]}],
        "categories": [{"id": 0, "name": "crop: oryza sativa"}, {"id": 1, "name": "weed: cyperus iria"},
                       {"id": 2, "name": "unused thing"}],
        "agcontexts": [{"id": 0, "crop_type": "rice", "bbch_growth_range": {"min": 13, "max": 21},
                        "camera_height": 1500, "camera_angle": 90, "lighting": "natural"}],
    }
    (tmp_path / "weedcoco.json").write_text(json.dumps(data))
    ds = read_coco(tmp_path / "weedcoco.json")
    s = ds[0]
    assert s.boxes.tolist() == [[10, 10, 30, 15], [40, 5, 70, 45]] and s.labels.tolist() == [1, 2]
    assert s.meta["crop"] == "rice" and s.meta["camera_height_m"] == 1.5 and s.meta["lighting"] == "natural"
    assert s.meta["growth_stage"] == {"min": 13, "max": 21}
    data["annotations"][0]["category_id"] = 2  # an unknown name that is now used
    (tmp_path / "weedcoco.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError, match="unused thing"):
        read_coco(tmp_path / "weedcoco.json")
    del data["annotations"][1]["bbox"]
    data["annotations"][0]["category_id"] = 0
    (tmp_path / "weedcoco.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError, match="bbox"):
        read_coco(tmp_path / "weedcoco.json")
    (tmp_path / "weedcoco.json").write_text("{not json")
    with pytest.raises(DatasetError, match="JSON"):
        read_coco(tmp_path / "weedcoco.json")


def _coco_file(tmp_path, **changes):
    Image.fromarray(np.zeros((50, 80, 3), np.uint8)).save(tmp_path / "im1.jpg")
    data = {"images": [{"id": 7, "file_name": "im1.jpg", "width": 80, "height": 50}],
            "annotations": [{"id": 1, "image_id": 7, "category_id": 0, "bbox": [10, 10, 20, 5]}],
            "categories": [{"id": 0, "name": "rice"}, {"id": 1, "name": "weed"}]}
    data.update(changes)
    (tmp_path / "c.json").write_text(json.dumps(data))
    return tmp_path / "c.json", data


@pytest.mark.parametrize("skip_bad", [False, True])
def test_malformed_coco_names_the_file_and_the_problem(tmp_path, skip_bad):
    path, data = _coco_file(tmp_path)
    data["images"].append({"id": 8, "file_name": "im1.jpg", "width": "abc", "height": 50})
    path.write_text(json.dumps(data))
    if skip_bad:  # the bad image entry is skipped and listed with its problem
        ds = read_coco(path, skip_bad=True)
        assert len(ds) == 1 and len(ds.skipped) == 1
        assert ds.skipped[0][0] == str(path) and "width" in ds.skipped[0][1] and "'abc'" in ds.skipped[0][1]
    else:
        with pytest.raises(DatasetError, match="width is not a non-negative whole number: 'abc'") as e:
            read_coco(path)
        assert e.value.file == str(path)
    path.write_text(json.dumps([data]))  # a list at the top level
    with pytest.raises(DatasetError, match="top level is a list") as e:
        read_coco(path, skip_bad=skip_bad)
    assert e.value.file == str(path)
    # a broken structure is the file's problem, with or without skip_bad
    _, good = _coco_file(tmp_path)
    for change, problem in ((lambda d: d["images"].append("notadict"), r"images\[1\] is not an object"),
                            (lambda d: d["images"][0].update(id=[7]), r"images\[0\] has no integer or string id"),
                            (lambda d: d["annotations"][0].update(image_id=[7]), "image_id is not an integer")):
        d = json.loads(json.dumps(good))
        change(d)
        path.write_text(json.dumps(d))
        with pytest.raises(DatasetError, match=problem) as e:
            read_coco(path, skip_bad=skip_bad)
        assert e.value.file == str(path)
    good["images"][0]["width"] = 10 ** 400  # valid JSON, no pixel count
    path.write_text(json.dumps(good))
    with pytest.raises(DatasetError, match="width is not a non-negative whole number" if not skip_bad
                       else "no usable samples") as e:
        read_coco(path, skip_bad=skip_bad)
    assert e.value.file == str(path)


def test_coco_annotation_of_an_unlisted_image_is_counted_not_silent(tmp_path):
    path, _ = _coco_file(tmp_path, annotations=[
        {"id": 1, "image_id": 7, "category_id": 0, "bbox": [10, 10, 20, 5]},
        {"id": 2, "image_id": 99, "category_id": 1, "bbox": [40, 5, 30, 40]}])
    ds = read_coco(path)
    assert len(ds) == 1 and ds[0].labels.tolist() == [1]
    assert ds.report.counts["unmatched_annotation"] == 1
    (f, reason, detail), = [e for e in ds.report.entries if e[1] == "unmatched_annotation"]
    assert f == str(path) and "99" in detail and "2" in detail


def test_duplicate_basenames_in_a_folder_are_reported(tmp_path):
    _make_voc(tmp_path / "train", {"a": [("rice", (1, 1, 20, 20))]}, layout="flat")
    _make_voc(tmp_path / "valid", {"a": [("weed", (1, 1, 20, 20))]}, layout="flat")
    ds = read_voc(tmp_path)
    assert len(ds) == 1
    dups = [f for f, r, _ in ds.report.entries if r == "duplicate_basename"]
    assert sorted(Path(f).name for f in dups) == ["a.png", "a.xml"]
    assert all("valid" in f for f in dups)  # the first one seen (train/) is kept


def test_a_duplicate_basename_never_pairs_across_folders(tmp_path):
    # a_train/a.png has no XML; b_valid holds a.png and a.xml: b_valid's box belongs on b_valid's image
    _make_voc(tmp_path / "b_valid", {"a": [("weed", (1, 1, 20, 20))]}, layout="flat")
    (tmp_path / "a_train").mkdir()
    Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(tmp_path / "a_train" / "a.png")
    ds = read_voc(tmp_path)
    assert len(ds) == 1 and ds[0].path.parent.name == "b_valid"
    assert [(Path(f).parent.name, r) for f, r, _ in ds.report.entries] == [("a_train", "duplicate_basename")]
    # consolidated layout with sub-folders: images/train/x.png goes with annotations/train/x.xml
    root = tmp_path / "sets"
    for split, name in (("train", "rice"), ("valid", "weed")):
        (root / "images" / split).mkdir(parents=True)
        (root / "annotations" / split).mkdir(parents=True)
        Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(root / "images" / split / "x.png")
        (root / "annotations" / split / "x.xml").write_text(_xml("x.png", 100, 80, [(name, (1, 1, 20, 20))]))
    ds = read_voc(root)
    assert len(ds) == 1 and ds[0].path.parent.name == "train" and ds[0].labels.tolist() == [1]
    # two images of one basename beside one XML: the XML's <filename> decides, not the basename
    flat = tmp_path / "flat"
    _make_voc(flat, {"p": [("rice", (1, 1, 20, 20))]}, layout="flat")
    Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(flat / "p.jpg")
    ds = read_voc(flat)
    assert len(ds) == 1 and ds[0].path.name == "p.png"
    assert [Path(f).name for f, r, _ in ds.report.entries if r == "unmatched_image"] == ["p.jpg"]


def test_open_dataset_specs(tmp_path):
    ds = open_dataset("synthetic:3:4:64")
    assert len(ds) == 4 and ds[0].image.shape == (64, 64, 3) and ds.name == "synthetic:3:4:64"
    assert all(s.meta["view"] == "top" for s in open_dataset("synthetic:3:2:64:top"))
    for bad in ("nonsense", "foo:bar", "synthetic:x:1", "synthetic:1:2:64:sideways", "synthetic:-1:2"):
        with pytest.raises(DatasetError):
            open_dataset(bad)
    with pytest.raises(DatasetError, match="no such"):
        open_dataset(f"voc:{tmp_path / 'missing'}")


def _counted(rice_weed):
    samples = []
    for i, (r, w) in enumerate(rice_weed):
        labels = [1] * r + [2] * w
        boxes = [[0, 0, 5, 5]] * len(labels)
        samples.append(Sample(f"i{i}", None, np.zeros((8, 8, 3), np.uint8), 8, 8, np.array(boxes, np.float32).reshape(-1, 4),
                              np.array(labels, np.int64)))
    return DetectionDataset(samples, name="counted")


def test_split_is_seeded_disjoint_and_stratified():
    rng = np.random.default_rng(0)
    spec = [(int(rng.integers(1, 4)), int(rng.random() < 0.3)) for _ in range(200)]
    ds = _counted(spec)
    tr, va, te = split_dataset(ds, (0.8, 0.1, 0.1), seed=5)
    ids = [s.image_id for d in (tr, va, te) for s in d]
    assert len(ids) == len(set(ids)) == 200
    assert (len(tr), len(va), len(te)) == (160, 20, 20)
    frac = [np.mean([s.has_weed for s in d]) for d in (tr, va, te)]
    assert max(frac) - min(frac) < 0.06  # weed-image share preserved in every split
    again = split_dataset(ds, (0.8, 0.1, 0.1), seed=5)
    assert [s.image_id for s in again[1]] == [s.image_id for s in va]
    assert [s.image_id for s in split_dataset(ds, seed=6)[1]] != [s.image_id for s in va]
    with pytest.raises(DatasetError):
        split_dataset(ds, (0.5, 0.6))


def test_stats_table_matches_spec_layout(tmp_path):
    a = _counted([(67, 10)])
    b = _counted([(5, 0), (3, 0)])
    table = stats_table({"Train": a, "Test": b})
    lines = table.splitlines()
    assert lines[0] == "| Split | Images | Rice boxes | Weed boxes | Ratio W:R |"
    assert lines[2] == "| Train | 1 | 67 | 10 | 1:6.7 |"
    assert "n/a" in lines[3]
    assert lines[4] == "| **Total** | **3** | **75** | **10** | **1:7.5** |"
    save_stats({"Train": a}, tmp_path)
    js = json.loads((tmp_path / "stats.json").read_text())
    assert js["Train"]["boxes"] == {"rice": 67, "weed": 10} and (tmp_path / "stats.md").is_file()


CWFID = os.environ.get("AGRINAV_DATA_DIR")


@pytest.mark.skipif(not CWFID or not (Path(CWFID) / "cwfid").is_dir(),
                    reason="needs the CWFID copy: set AGRINAV_DATA_DIR (CI: /work/shared/data) with cwfid/ in it")
def test_cwfid_reader_and_split_quirk():
    root = Path(CWFID) / "cwfid"
    sp = cwfid_split(root)
    assert len(sp["train"]) == 39 and len(sp["test"]) == 21
    assert 28 in sp["test"] and 28 not in sp["train"] and not set(sp["train"]) & set(sp["test"])
    tr = open_dataset(f"cwfid:{root}:train")
    te = open_dataset(f"cwfid:{root}:test")
    assert (len(tr), len(te)) == (39, 21)
    assert "cwfid_028" in {s.image_id for s in te} and "cwfid_028" not in {s.image_id for s in tr}
    allds = read_cwfid(root)
    labels = np.concatenate([s.labels for s in allds])
    assert int(np.sum(labels == 1)) == 162  # every crop (carrot) polygon -> label 1
    assert int(np.sum(labels == 2)) + allds.report.counts["degenerate_box"] == 332
    for s in allds:
        assert (s.width, s.height) == (1296, 966)
        assert np.all(s.boxes[:, :2] >= 0) and np.all(s.boxes[:, 2] <= 1295) and np.all(s.boxes[:, 3] <= 965)
        assert np.all(s.boxes[:, 2:] > s.boxes[:, :2])
    assert allds.load_image(0).shape == (966, 1296, 3)


def test_command_line(tmp_path, capsys):
    from agrinav.perception.data.__main__ import main

    assert main(["synth", "2", "3", "--size", "64", "--out", str(tmp_path / "syn")]) == 0
    assert main(["consolidate", str(tmp_path / "syn"), "--out", str(tmp_path / "flat")]) == 0
    rep = json.loads((tmp_path / "flat" / "read_report.json").read_text())
    assert rep["samples"] == 3
    assert main(["stats", f"voc:{tmp_path / 'flat'}", "--split", "0.34,0.33,0.33", "--out", str(tmp_path / "st")]) == 0
    out = capsys.readouterr().out
    assert "| Split | Images | Rice boxes | Weed boxes | Ratio W:R |" in out and "**Total**" in out
    assert json.loads((tmp_path / "st" / "stats.json").read_text())
    assert main(["frobnicate"]) == 2


def _with_difficult(ds):
    for s in ds.samples:
        s.difficult = np.arange(len(s.labels)) % 2 == 1  # the second box of each image
    return ds


def test_difficult_flags_round_trip_voc_and_coco(tmp_path):
    ds = _with_difficult(_small_dataset())
    assert sum(int(s.difficult.sum()) for s in ds) == 2
    back = read_voc(write_voc(ds, tmp_path / "voc"))
    xml = (tmp_path / "voc" / "annotations" / "s1.xml").read_text()
    assert "<difficult>1</difficult>" in xml and "<difficult>0</difficult>" in xml
    for a, b in zip(ds, back):
        assert np.array_equal(a.difficult, b.difficult)
    path = write_coco(ds, tmp_path / "coco" / "annotations.json")
    assert [a["iscrowd"] for a in json.loads(path.read_text())["annotations"]][:3] == [0, 0, 1]
    cback = read_coco(path)
    for a, b in zip(ds, cback):
        assert np.array_equal(a.difficult, b.difficult) and np.array_equal(a.labels, b.labels)
    assert cback.report.counts["crowd_difficult"] == 2


def test_difficult_flag_parsing_and_bad_value(tmp_path):
    root = tmp_path / "v"
    _make_voc(root, {"a": [("rice", (10, 10, 30, 30)), ("weed", (40, 10, 60, 30))]})
    xml = root / "annotations" / "a.xml"
    text = xml.read_text()
    assert not read_voc(root).samples[0].difficult.any()  # no <difficult>: not difficult
    xml.write_text(text.replace("</name>", "</name><difficult>1</difficult>", 1))
    assert read_voc(root).samples[0].difficult.tolist() == [True, False]
    xml.write_text(text.replace("</name>", "</name><difficult>maybe</difficult>", 1))
    with pytest.raises(DatasetError, match=r"a\.xml.*<difficult> is 'maybe'"):
        read_voc(root)


def test_sample_rejects_wrong_number_of_difficult_flags():
    with pytest.raises(DatasetError, match="2 boxes but 1 difficult flags"):
        Sample("x", None, None, 10, 10, np.zeros((2, 4)), np.array([1, 2]), difficult=np.array([True]))


def test_crowd_regions_carry_an_rle_mask_and_per_box_meta_follows_the_kept_boxes(tmp_path):
    from pycocotools.coco import COCO

    ds = _with_difficult(_small_dataset())
    for s in ds.samples:
        s.meta["box_kinds"] = ["rice", "grass"][:len(s.labels)]
    path = write_coco(ds, tmp_path / "c.json")
    coco = COCO(str(path))
    crowd = [a for a in coco.dataset["annotations"] if a["iscrowd"]]
    m = coco.annToMask(crowd[0])  # a valid RLE of the box [50, 5, 89, 59.5]
    assert m.shape == (60, 90) and m[30, 70] == 1 and m[2, 70] == 0 and m[30, 40] == 0
    # dropping the weed class drops boxes: the per-box meta lists keep the entries of the boxes that stay
    back = read_coco(path, class_map={"weed": None})
    kept = [s for s in back if len(s.labels) == 1 and s.image_id in ("s1", "s3")]
    assert kept and all(s.meta["box_kinds"] == ["rice"] for s in kept)
    assert read_coco(path).samples[1].meta["box_kinds"] == ["rice", "grass"]  # nothing dropped: kept
    # the same through VOC, and a list of another length than the boxes is left out
    ds.samples[0].meta["box_other"] = [1, 2, 3]
    write_voc(ds, tmp_path / "v")
    vback = {s.image_id: s for s in read_voc(tmp_path / "v", class_map={"weed": None})}
    assert all(v.meta["box_kinds"] == ["rice"] for k, v in vback.items() if k in ("s1", "s3"))
    assert "box_other" not in vback[ds.samples[0].image_id].meta


def test_xmls_of_one_basename_naming_their_own_images_are_both_read(tmp_path):
    # cam1/0001.xml names cam1_0001.png, cam2/0001.xml names cam2_0001.png: no image is called 0001,
    # so each XML pairs through its <filename>; neither may overwrite the other
    for cam, name in (("cam1", "rice"), ("cam2", "weed")):
        (tmp_path / cam).mkdir()
        Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(tmp_path / cam / f"{cam}_0001.png")
        (tmp_path / cam / "0001.xml").write_text(_xml(f"{cam}_0001.png", 100, 80, [(name, (1, 1, 20, 20))]))
    ds = read_voc(tmp_path)
    assert sorted(s.path.name for s in ds.samples) == ["cam1_0001.png", "cam2_0001.png"]
    assert sorted(int(s.labels[0]) for s in ds.samples) == [1, 2]
    assert not [e for e in ds.report.entries if e[1] in ("unmatched_image", "unmatched_annotation")]


def test_coco_iscrowd_must_be_0_or_1_and_category_ids_integers(tmp_path):
    ann = {"id": 1, "image_id": 7, "category_id": 0, "bbox": [10, 10, 20, 5]}
    for flag, crowd in ((0, False), (1, True), (False, False), (None, False)):
        path, _ = _coco_file(tmp_path, annotations=[{**ann, "iscrowd": flag}])
        assert read_coco(path)[0].difficult.tolist() == [crowd]
    path, _ = _coco_file(tmp_path, annotations=[{**ann, "iscrowd": "0"}])  # not a crowd by truthiness
    with pytest.raises(DatasetError, match="iscrowd must be 0 or 1, got '0'") as e:
        read_coco(path)
    assert e.value.file == str(path)
    for bad in ("rice", 0.5, True):
        path, _ = _coco_file(tmp_path, categories=[{"id": bad, "name": "rice"}])
        with pytest.raises(DatasetError, match=f"category 'rice' has a non-integer id {bad!r}"):
            read_coco(path)


def test_cwfid_ignores_stray_files_beside_its_annotations(tmp_path):
    root = tmp_path / "cwfid"
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    Image.fromarray(np.full((40, 60, 3), 90, np.uint8)).save(root / "images" / "001_image.png")
    (root / "annotations" / "001_annotation.yaml").write_text(
        "annotation:\n- type: weed\n  points:\n    x: [5, 30, 30]\n    y: [5, 5, 20]\nfilename: 001_image.png\n")
    (root / "annotations" / "backup_annotation.yaml").write_text("junk")
    (root / "annotations" / "._001_annotation.yaml").write_text("junk")
    ds = read_cwfid(root)
    assert len(ds) == 1 and ds[0].labels.tolist() == [2]


def test_two_folders_that_reuse_frame_names_keep_all_their_pairs(tmp_path):
    """Camera counters repeat across sessions: day1/IMG_0001 and day2/IMG_0001, each beside its own XML,
    are two samples (the second named by its folder), not one and a dropped duplicate; a byte-for-byte
    copy of a kept image stays a duplicate; consolidation keeps them apart too."""
    rng = np.random.default_rng(5)
    root = tmp_path / "field"
    for day, name in (("day1", "rice"), ("day2", "weed")):
        (root / day).mkdir(parents=True)
        for k in range(2):
            Image.fromarray(rng.integers(0, 255, (80, 100, 3), dtype=np.uint8)).save(root / day / f"IMG_{k}.png")
            (root / day / f"IMG_{k}.xml").write_text(_xml(f"IMG_{k}.png", 100, 80, [(name, (1, 1, 20, 20))]))
    # a devkit-layout third session: its layout folders do not go into the id
    dev = root / "day3"
    (dev / "JPEGImages").mkdir(parents=True)
    (dev / "Annotations").mkdir()
    Image.fromarray(rng.integers(0, 255, (80, 100, 3), dtype=np.uint8)).save(dev / "JPEGImages" / "IMG_0.png")
    (dev / "Annotations" / "IMG_0.xml").write_text(_xml("IMG_0.png", 100, 80, [("weed", (2, 2, 30, 30))]))
    ds = read_voc(root)
    ids = {s.image_id: (s.path.parent.name, s.labels.tolist()) for s in ds}
    assert ids == {"IMG_0": ("day1", [1]), "IMG_1": ("day1", [1]), "day2_IMG_0": ("day2", [2]),
                   "day2_IMG_1": ("day2", [2]), "day3_IMG_0": ("JPEGImages", [2])}
    assert "duplicate_basename" not in ds.report.counts
    rep = consolidate([root], tmp_path / "flat")
    assert rep.matched == 5 and not rep.duplicates
    flat = read_voc(tmp_path / "flat")
    assert sorted(s.image_id for s in flat) == sorted(ids)
    assert {s.image_id: s.labels.tolist() for s in flat} == {k: v[1] for k, v in ids.items()}
    # the same photo exported into two splits is one sample, whatever its second XML says
    (root / "day4").mkdir()
    (root / "day4" / "IMG_1.png").write_bytes((root / "day2" / "IMG_1.png").read_bytes())
    (root / "day4" / "IMG_1.xml").write_text(_xml("IMG_1.png", 100, 80, [("rice", (1, 1, 20, 20))]))
    ds = read_voc(root)
    assert len(ds) == 5
    assert sorted(Path(f).parent.name for f, r, _ in ds.report.entries if r == "duplicate_basename") == ["day4", "day4"]


def test_bad_boxes_are_named_as_their_file_names_them(tmp_path):
    """A VOC object keeps its place in the XML when an ignored class before it is dropped; a COCO box is
    named by its annotation id, in the json, for its image."""
    _make_voc(tmp_path / "v", {"a": [("stone", (1, 1, 9, 9)), ("rice", (1, 1, 20, 20)), ("weed", (700, 20, 760, 90))]})
    with pytest.raises(DatasetError) as e:
        read_voc(tmp_path / "v", class_map={"stone": None})
    assert "object 2 [700.0, 20.0, 760.0, 90.0] lies outside the 100x80 image" in str(e.value)
    d = tmp_path / "c"
    d.mkdir()
    Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(d / "p.png")
    (d / "annotations.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "p.png", "width": 100, "height": 80}],
        "categories": [{"id": 1, "name": "rice"}],
        "annotations": [{"id": 56, "image_id": 1, "category_id": 1, "bbox": [1, 1, 10, 10]},
                        {"id": 57, "image_id": 1, "category_id": 1, "bbox": [700, 20, 60, 70]}]}))
    with pytest.raises(DatasetError) as e:
        read_coco(d)
    assert Path(e.value.file) == d / "annotations.json"
    assert "image p.png: annotation 57 (bbox [700, 20, 60, 70], x y w h) lies outside the 100x80 image" in str(e.value)


def test_swapped_sides_pass_the_index_only_with_an_exif_turn(tmp_path):
    """An annotation of 120 x 160 on a 160 x 120 file is a turned photo only if its EXIF says so; without
    the tag it is a mismatch, named when the folder is read (not hours into training)."""
    root = tmp_path / "v"
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    (root / "annotations" / "a.xml").write_text(_xml("a.jpg", 120, 160, [("rice", (5, 5, 60, 90))]))
    Image.fromarray(np.zeros((120, 160, 3), np.uint8)).save(root / "images" / "a.jpg")  # 160 wide, no tag
    with pytest.raises(DatasetError) as e:
        read_voc(root)
    assert "image is 160x120 px but a.xml says 120x160" in str(e.value)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees to display
    Image.fromarray(np.zeros((120, 160, 3), np.uint8)).save(root / "images" / "a.jpg", exif=exif)
    ds = read_voc(root)
    assert ds.load_image(0).shape == (160, 120, 3)  # turned as the labeller saw it


def test_decoded_names_a_truncated_image_that_the_header_read_let_through(tmp_path, capsys):
    from agrinav import cli as main_cli

    _make_voc(tmp_path / "v", {"a": [("rice", (1, 1, 20, 20))], "b": [("weed", (1, 1, 20, 20))]})
    good = tmp_path / "v" / "images" / "b.png"
    good.write_bytes(good.read_bytes()[:200])  # header intact, pixels cut off
    ds = read_voc(tmp_path / "v")
    assert len(ds) == 2  # the header read cannot tell
    with pytest.raises(DatasetError) as e:
        ds.decoded()
    assert "b.png" in str(e.value)
    kept = read_voc(tmp_path / "v").decoded(skip_bad=True)
    assert [s.image_id for s in kept] == ["a"] and kept.report.counts["skipped_bad"] == 1
    assert main_cli.main(["data", "stats", f"voc:{tmp_path / 'v'}", "--decode"]) == 2
    assert "b.png: corrupt or unreadable image" in capsys.readouterr().err
    assert main_cli.main(["data", "split", f"voc:{tmp_path / 'v'}", "--out", str(tmp_path / "s")]) == 2
    assert not (tmp_path / "s" / "train").exists()


def _coco_json(images, anns):
    return json.dumps({"images": images, "categories": [{"id": 1, "name": "rice"}, {"id": 2, "name": "weed"}],
                       "annotations": anns})


def test_coco_exports_with_the_json_in_an_annotations_folder_are_read_as_exported(tmp_path):
    """CVAT's COCO 1.0 (annotations/instances_default.json + images/<task>/...) and COCO's own layout
    (annotations/instances_val2017.json + val2017/...) read from the folder or the json; a zip and a
    folder of several jsons get a line saying what to do."""
    cvat = tmp_path / "cvat"
    (cvat / "annotations").mkdir(parents=True)
    (cvat / "images" / "cam1").mkdir(parents=True)
    Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(cvat / "images" / "cam1" / "f0.jpg")
    (cvat / "annotations" / "instances_default.json").write_text(_coco_json(
        [{"id": 1, "file_name": "cam1/f0.jpg", "width": 100, "height": 80}],
        [{"id": 1, "image_id": 1, "category_id": 2, "bbox": [1, 1, 20, 20]}]))
    for spec in (cvat, cvat / "annotations" / "instances_default.json"):
        ds = read_coco(spec)
        assert [s.path for s in ds] == [cvat / "images" / "cam1" / "f0.jpg"] and ds[0].labels.tolist() == [2]
    coco = tmp_path / "coco"
    (coco / "annotations").mkdir(parents=True)
    (coco / "val2017").mkdir()
    Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(coco / "val2017" / "000001.jpg")
    (coco / "annotations" / "instances_val2017.json").write_text(_coco_json(
        [{"id": 7, "file_name": "000001.jpg", "width": 100, "height": 80}],
        [{"id": 1, "image_id": 7, "category_id": 1, "bbox": [1, 1, 20, 20]}]))
    assert [s.path for s in read_coco(coco)] == [coco / "val2017" / "000001.jpg"]
    (coco / "annotations" / "instances_train2017.json").write_text("{}")
    with pytest.raises(DatasetError, match="several json files .*: name the COCO file"):
        read_coco(coco)
    z = tmp_path / "export.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.write(cvat / "annotations" / "instances_default.json", "instances_default.json")
    with pytest.raises(DatasetError, match="a zip/tar archive: unpack it"):
        read_coco(z)


def test_split_parts_are_named_so_that_no_part_reads_as_a_dataset_spec():
    ds = open_dataset("synthetic:3:10:64")
    assert [p.name for p in split_dataset(ds, (0.6, 0.2, 0.2))] == [
        "synthetic:3:10:64 [train]", "synthetic:3:10:64 [val]", "synthetic:3:10:64 [test]"]


def test_problems_in_an_archive_name_its_member_not_a_temporary_copy(tmp_path):
    src = _make_voc(tmp_path / "src", {"a": [("rice", (1, 1, 20, 20))], "b": [("weed", (700, 20, 760, 90))]},
                    layout="flat")
    (src / "lonely.xml").write_text(_xml("nowhere.png", 100, 80, [("rice", (1, 1, 5, 5))]))
    z = tmp_path / "export.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in sorted(src.iterdir()):
            zf.write(f, f"set1/{f.name}")
    with pytest.raises(DatasetError) as e:
        read_voc(z)
    assert e.value.file == f"{z}:set1/b.xml" and "object 0" in e.value.problem
    ds = read_voc(z, skip_bad=True)
    assert ds.skipped == [(f"{z}:set1/b.xml", "object 0 [700.0, 20.0, 760.0, 90.0] lies outside the 100x80 image")]
    assert (f"{z}:set1/lonely.xml", "unmatched_annotation") in [(f, r) for f, r, _ in ds.report.entries]
    # a truncated image inside the archive, found when its pixels are decoded
    a = src / "a.png"
    a.write_bytes(a.read_bytes()[:120])
    z2 = tmp_path / "cut.zip"
    with zipfile.ZipFile(z2, "w") as zf:
        zf.write(a, "a.png")
        zf.write(src / "a.xml", "a.xml")
    with pytest.raises(DatasetError) as e:
        read_voc(z2).decoded()
    assert e.value.file == f"{z2}:a.png"


def test_a_size_error_in_an_archive_names_the_xml_the_user_has(tmp_path):
    """Two IMG pairs in day1/ and day2/ of a zip (the second is read as day2_IMG): a size mismatch names
    day2's XML as the member it is, not the renamed copy (day2_IMG.xml) the user never had."""
    z = tmp_path / "export.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for k, (day, (w, h)) in enumerate((("day1", (100, 80)), ("day2", (80, 100)))):
            img = tmp_path / f"{day}.png"
            Image.fromarray(np.full((80, 100, 3), k, np.uint8)).save(img)  # two photos, not copies of one
            zf.write(img, f"{day}/images/IMG.png")
            zf.writestr(f"{day}/annotations/IMG.xml", _xml("IMG.png", w, h, [("rice", (1, 1, 20, 20))]))
    with pytest.raises(DatasetError) as e:
        read_voc(z)
    assert e.value.file == f"{z}:day2/images/IMG.png"
    assert e.value.problem == f"image is 100x80 px but {z}:day2/annotations/IMG.xml says 80x100"



def test_a_left_out_copy_in_an_archive_is_logged_as_its_member(tmp_path, caplog):
    """The same photo in two folders of a zip: the copy left out is logged as ARCHIVE:member, not as the
    temporary folder the archive was unpacked into (gone after the run)."""
    z = tmp_path / "export.zip"
    img = tmp_path / "IMG.png"
    Image.fromarray(np.zeros((80, 100, 3), np.uint8)).save(img)
    with zipfile.ZipFile(z, "w") as zf:
        for day in ("day1", "day2"):
            zf.write(img, f"{day}/images/IMG.png")
            zf.writestr(f"{day}/annotations/IMG.xml", _xml("IMG.png", 100, 80, [("rice", (1, 1, 20, 20))]))
    with caplog.at_level("WARNING"):
        ds = read_voc(z)
    assert len(ds) == 1
    said = [r.getMessage() for r in caplog.records if "left out" in r.getMessage()]
    assert said and all(f"{z}:day2/" in m and "agrinav_voc_" not in m for m in said)
