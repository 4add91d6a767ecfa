"""``agrinav data check`` (near-duplicate images, conflicting boxes) and ``data split --group``."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from agrinav.perception.data import DetectionDataset, Sample, open_dataset
from agrinav.perception.data.__main__ import main as data_main
from agrinav.perception.data.check import (MAX_DISTANCE, box_conflicts, check_datasets, copy_distances, phash,
                                           groups_of, near_pairs, nearest_distance)
from agrinav.perception.data.splits import image_groups, split_indices
from agrinav.perception.data.voc import write_voc


def bits(a: int, b: int) -> int:
    return bin(a ^ b).count("1")


def jpeg_half(image: np.ndarray) -> np.ndarray:
    """What a re-export does to a frame: half size, JPEG quality 60."""
    from PIL import Image

    small = Image.fromarray(image).resize((image.shape[1] // 2, image.shape[0] // 2), Image.BILINEAR)
    buf = io.BytesIO()
    small.save(buf, "JPEG", quality=60)
    return np.asarray(Image.open(buf).convert("RGB"))


@pytest.fixture(scope="module")
def frames():
    return open_dataset("synthetic:41:12:128")


def test_phash_follows_its_definition():
    # a flat image has only its DC coefficient: the one bit above the median (0) is bit 0
    assert phash(np.full((40, 60, 3), 90, np.uint8)) == 1
    # any image: the same bits as the definition written with scipy's DCT
    import cv2
    from scipy.fft import dctn

    img = np.random.default_rng(3).integers(0, 256, (70, 90, 3), dtype=np.uint8)
    grey = cv2.resize(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32), (32, 32), interpolation=cv2.INTER_AREA)
    low = dctn(grey.astype(np.float64), norm="ortho")[:8, :8].reshape(-1)
    assert phash(img) == sum(1 << k for k in range(64) if low[k] > np.median(low))


def test_a_re_exported_frame_is_a_near_duplicate_and_other_frames_are_not(frames):
    hashes = [phash(frames.load_image(i)) for i in range(len(frames))]
    for i in range(len(frames)):
        assert bits(hashes[i], phash(jpeg_half(frames.load_image(i)))) <= MAX_DISTANCE
    others = [bits(hashes[i], hashes[j]) for i in range(len(frames)) for j in range(i + 1, len(frames))]
    assert min(others) > MAX_DISTANCE
    h = np.array(hashes, np.uint64)
    assert nearest_distance(h) == min(others) and nearest_distance(h[:1]) is None


def test_near_pairs_within_and_across_and_their_groups():
    h = np.array([0b0, 0b1, 0b11, 0xFFFF, 0xFFFF0000], np.uint64)
    # 0~1 (1 bit), 0~3 (2), 1~3 (1); 0xFFFF is 14 bits from 3
    assert near_pairs(h, max_distance=2) == [(0, 1, 1), (0, 2, 2), (1, 2, 1)]
    assert near_pairs(h, max_distance=1) == [(0, 1, 1), (1, 2, 1)]
    # the chain 0-1-2 is one group although 0 and 2 are 2 bits apart
    assert list(groups_of(5, near_pairs(h, max_distance=1))) == [0, 0, 0, 3, 4]
    assert near_pairs(h[:2], np.array([0b1, 0xFFFF], np.uint64), max_distance=0) == [(1, 0, 0)]
    assert near_pairs(h, max_distance=1, block=2) == near_pairs(h, max_distance=1)


def test_box_conflicts_name_double_annotations_and_label_conflicts():
    s = Sample("x", None, np.zeros((50, 50, 3), np.uint8), 50, 50,
               np.array([[0, 0, 20, 20], [0, 0, 20, 19.5], [30, 30, 45, 45], [30, 30, 45, 45], [0, 30, 10, 40]]),
               np.array([1, 1, 1, 2, 2]))
    c = box_conflicts(s)
    assert [(x["boxes"], x["kind"]) for x in c] == [([0, 1], "same_class"), ([2, 3], "class_conflict")]
    assert c[0]["xyxy"] == [[0.0, 0.0, 20.0, 20.0], [0.0, 0.0, 20.0, 19.5]]
    assert c[1]["labels"] == ["rice", "weed"] and c[0]["iou"] == pytest.approx(0.975)
    assert [x["boxes"] for x in box_conflicts(s, iou=0.99)] == [[2, 3]]


def _with_copies(frames, copies: dict[int, int]) -> DetectionDataset:
    """``frames`` plus, for each {source: n}, n re-exported copies of image ``source``."""
    samples = [Sample(s.image_id, None, frames.load_image(i), s.width, s.height, s.boxes, s.labels)
               for i, s in enumerate(frames.samples)]
    for src, n in copies.items():
        s = frames.samples[src]
        for k in range(n):
            img = jpeg_half(frames.load_image(src))
            samples.append(Sample(f"{s.image_id}_copy{k}", None, img, img.shape[1], img.shape[0], s.boxes / 2,
                                  s.labels))
    return DetectionDataset(samples, name="with copies")


def test_check_datasets_finds_the_copy_across_sets(frames):
    train = DetectionDataset(frames.samples[:8], name="train")
    test = _with_copies(DetectionDataset(frames.samples[8:], name="test"), {0: 1})  # a copy of frames[8] in test
    test.samples.append(Sample("leak", None, jpeg_half(frames.load_image(2)), 64, 64, frames.samples[2].boxes / 2,
                               frames.samples[2].labels))
    r = check_datasets({"train": train, "test": test})
    assert r["sets"]["test"]["near_duplicate_pairs"] == 1 and r["sets"]["test"]["images_in_groups"] == 2
    assert r["sets"]["train"]["near_duplicate_pairs"] == 0
    assert [(p["a"], p["b"]) for p in r["across"]] == [(frames.samples[2].image_id, "leak")]
    assert r["nearest_bits_across"]["train | test"] <= MAX_DISTANCE


def test_copy_distances_show_what_the_hash_sees(frames):
    d = copy_distances(frames, limit=6)
    assert d["half size, JPEG 50"]["caught"] == 1.0 and d["brightness x1.15"]["max"] <= MAX_DISTANCE
    assert d["mirrored"]["caught"] == 0.0 and d["mirrored"]["median"] > 20


def test_split_group_near_duplicates_keeps_copies_in_one_part(frames):
    ds = _with_copies(frames, {0: 3, 1: 3, 2: 3, 3: 3})  # 12 + 12 images, four groups of four
    groups = image_groups(ds, "near-duplicates")
    assert len(set(groups)) == 12
    for seed in range(5):
        parts = split_indices(ds, (0.5, 0.25, 0.25), seed=seed, groups=groups)
        where = {i: k for k, part in enumerate(parts) for i in part}
        assert sorted(where) == list(range(len(ds)))
        for g in set(groups):
            assert len({where[i] for i in range(len(ds)) if groups[i] == g}) == 1
        assert abs(len(parts[0]) - 12) <= 4  # a part misses its share by a group at most
    # without groups some copy lands in another part than its original: the leak the option prevents
    split_apart = 0
    for seed in range(5):
        where = {i: k for k, part in enumerate(split_indices(ds, (0.5, 0.25, 0.25), seed=seed)) for i in part}
        split_apart += any(len({where[i] for i in range(len(ds)) if groups[i] == g}) > 1 for g in set(groups))
    assert split_apart >= 4


def _grouped(spec) -> tuple[DetectionDataset, list[int]]:
    """A dataset of groups: per (images, rice boxes, weed boxes) one group of that many images."""
    samples, groups = [], []
    for g, (n, rice, weed) in enumerate(spec):
        for k in range(n):
            labels = [1] * rice + [2] * weed
            samples.append(Sample(f"g{g}_{k}", None, np.zeros((8, 8, 3), np.uint8), 8, 8,
                                  np.array([[0, 0, 4, 4]] * len(labels), np.float32).reshape(-1, 4), np.array(labels)))
            groups.append(g)
    return DetectionDataset(samples, name="groups"), groups


def test_grouped_split_counts_all_strata_together():
    """Nine groups of five, three per stratum: each stratum alone would give all its groups to train, so
    val and test would stay empty; counted over all images the parts get 35 / 5 / 5 on every seed."""
    ds, groups = _grouped([(5, 1, 0)] * 3 + [(5, 0, 1)] * 3 + [(5, 1, 1)] * 3)
    for seed in range(20):
        parts = split_indices(ds, (0.8, 0.1, 0.1), seed=seed, groups=groups)
        assert [len(p) for p in parts] == [35, 5, 5]
    # a zero fraction gets nothing
    assert len(split_indices(ds, (0.5, 0.5, 0.0), seed=0, groups=groups)[2]) == 0


def test_grouped_split_places_a_large_group_first():
    """One group of 30 and 20 single images: the group goes to train on every seed, and the singles
    fill the parts to their shares exactly (before, 13 of 200 seeds gave 48 / 1 / 1)."""
    ds, groups = _grouped([(30, 1, 0)] + [(1, 1, 0)] * 20)
    for seed in range(50):
        parts = split_indices(ds, (0.8, 0.1, 0.1), seed=seed, groups=groups)
        assert [len(p) for p in parts] == [40, 5, 5] and set(range(30)) <= set(parts[0])


def test_grouped_split_of_single_images_keeps_the_weed_share():
    ds, groups = _grouped([(1, 1, 0)] * 160 + [(1, 1, 1)] * 40)
    for seed in range(5):
        parts = split_indices(ds, (0.8, 0.1, 0.1), seed=seed, groups=groups)
        assert [len(p) for p in parts] == [160, 20, 20]
        assert [sum(1 for i in p if i >= 160) for p in parts] == [32, 4, 4]


def test_split_group_folder(tmp_path):
    samples = []
    for k, folder in enumerate(["day1", "day1", "day2", "day2", "day3", "day3"]):
        samples.append(Sample(f"i{k}", tmp_path / folder / f"i{k}.jpg", None, 8, 8, np.array([[0, 0, 4, 4]]),
                              np.array([1])))
    ds = DetectionDataset(samples, name="days")
    groups = image_groups(ds, "folder")
    assert groups[0] == groups[1] != groups[2] == groups[3]
    parts = split_indices(ds, (0.34, 0.33, 0.33), seed=0, groups=groups)
    assert sorted(len(p) for p in parts) == [2, 2, 2] and all(p[0] // 2 == p[1] // 2 for p in parts)
    with pytest.raises(ValueError, match="near-duplicates or folder"):
        image_groups(ds, "field")


def test_check_and_split_commands(frames, tmp_path, capsys):
    write_voc(DetectionDataset(frames.samples[:6], name="a"), tmp_path / "train")
    write_voc(_with_copies(DetectionDataset(frames.samples[6:], name="b"), {}), tmp_path / "test")
    # a re-export of a train image, slipped into test
    from PIL import Image

    Image.fromarray(frames.load_image(1)).save(tmp_path / "test" / "images" / "slipped.jpg", quality=70)
    xml = (tmp_path / "train" / "annotations" / f"{frames.samples[1].image_id}.xml").read_text()
    (tmp_path / "test" / "annotations" / "slipped.xml").write_text(
        xml.replace(f"{frames.samples[1].image_id}.png", "slipped.jpg"))
    specs = [f"voc:{tmp_path / 'train'}", f"voc:{tmp_path / 'test'}"]
    assert data_main(["check", *specs, "--out", str(tmp_path / "chk"), "-q"]) == 0
    out = capsys.readouterr().out
    assert "across sets: 1 near-duplicate pairs" in out and "slipped.jpg" in out and "test set leaks" in out
    report = json.loads((tmp_path / "chk" / "check.json").read_text())
    assert report["across"][0]["b"].endswith("slipped.jpg")
    assert data_main(["check", *specs, "--strict", "-q"]) == 1
    assert data_main(["check", specs[0], "--strict", "-q"]) == 0
    with pytest.raises(SystemExit):
        data_main(["check", specs[0], "--max-distance", "65"])
    # split with the copies grouped: every copy in its original's part
    ds = _with_copies(frames, {0: 2, 5: 2})
    write_voc(ds, tmp_path / "all")
    assert data_main(["split", f"voc:{tmp_path / 'all'}", "--out", str(tmp_path / "sp"), "--group",
                      "near-duplicates", "--fractions", "0.5,0.25,0.25"]) == 0
    assert "2 groups of several images, each kept in one part" in capsys.readouterr().out
    assignment = json.loads((tmp_path / "sp" / "split.json").read_text())
    where = assignment["images"]
    for src in (0, 5):
        sid = frames.samples[src].image_id
        assert where[f"{sid}_copy0"] == where[f"{sid}_copy1"] == where[sid]
    assert assignment["group"] == "near-duplicates" and assignment["groups_kept_together"] == 2
    # a consolidated folder holds one folder: --group folder cannot split it, and says why
    assert data_main(["split", f"voc:{tmp_path / 'all'}", "--out", str(tmp_path / "sp2"), "--group", "folder"]) == 2
    assert "every image is in one folder" in capsys.readouterr().err


def test_check_says_what_the_reader_left_out_and_keep_empty_checks_it(frames, tmp_path, capsys):
    empty = Sample("bare_mud", None, frames.load_image(0)[:, ::-1].copy(), frames.samples[0].width,
                   frames.samples[0].height, np.zeros((0, 4)), np.zeros(0, np.int64))
    write_voc(DetectionDataset(frames.samples[:3] + [empty], name="e"), tmp_path / "v")
    assert data_main(["check", f"voc:{tmp_path / 'v'}", "-q"]) == 0
    out = capsys.readouterr().out
    assert "not checked, as the reader dropped them: no_valid_box=1" in out and "--keep-empty" in out
    assert ": 3 images" in out
    assert data_main(["check", f"voc:{tmp_path / 'v'}", "-q", "--keep-empty"]) == 0
    out = capsys.readouterr().out
    assert ": 4 images" in out and "not checked" not in out


def test_cwfid_train_and_test_hold_no_near_duplicates():
    """The real field images: no two distinct ones within the default distance, train and test apart (the
    figures DATASETS.md quotes: the closest two 16 bits apart within train and across the split)."""
    from conftest import real_data

    root = real_data("cwfid", "the CWFID near-duplicate check")
    train, test = open_dataset(f"cwfid:{root}:train"), open_dataset(f"cwfid:{root}:test")
    r = check_datasets({"train": train, "test": test})
    assert r["across"] == [] and r["sets"]["train"]["near_duplicate_pairs"] == 0
    assert r["nearest_bits_across"]["train | test"] == 16 and r["sets"]["train"]["nearest_bits"] == 16
    assert r["sets"]["test"]["nearest_bits"] == 18


def test_bit_count_without_numpy_2(monkeypatch):
    """numpy before 2.0 has no bitwise_count: the byte-wise count gives the same bits."""
    from agrinav.perception.data.check import bit_count

    x = np.random.default_rng(0).integers(0, 2 ** 63, (5, 7), dtype=np.uint64) | np.uint64(2 ** 63)
    want = np.array([[bin(int(v)).count("1") for v in row] for row in x])
    assert (bit_count(x) == want).all()
    monkeypatch.delattr(np, "bitwise_count", raising=False)
    assert (bit_count(x) == want).all() and bit_count(x).shape == (5, 7)


def test_grouped_split_is_greedy_as_documented():
    """DATASETS.md's example of what the greedy rule misses: groups 3, 3, 2, 2, 2 split 0.5 / 0.5 give
    7 / 5 where 6 / 6 exists (a better placement would change this figure and the docs with it)."""
    ds, groups = _grouped([(3, 1, 0), (3, 1, 0), (2, 1, 0), (2, 1, 0), (2, 1, 0)])
    assert sorted(len(p) for p in split_indices(ds, (0.5, 0.5), seed=0, groups=groups)) == [5, 7]


def test_a_tile_of_a_test_image_is_a_leak_and_a_namesake_is_not(frames):
    from agrinav.perception.data.tiles import parse_tiles, tile_dataset

    train = tile_dataset(DetectionDataset(frames.samples[:6], name="photos"), parse_tiles("2x2"), name="train tiles")
    test = DetectionDataset(frames.samples[4:], name="test")
    r = check_datasets({"train": train, "test": test})
    assert r["across"] == []  # a crop is no near-duplicate of its photo: the hash alone misses the leak
    leaks = r["tiles_across"]
    assert sorted((p["kind"], p["photo"], p["set_a"], p["set_b"]) for p in leaks) == sorted(
        ("tile_of_image", frames.samples[k].image_id, "train", "test") for k in (4, 5) for _ in range(4))
    assert all(p["distance"] <= MAX_DISTANCE for p in leaks)
    # the same ids on other photos (COCO's numeric ids in two exports): the pixels say no
    namesakes = DetectionDataset([Sample(s.image_id, None, frames.load_image(k), s.width, s.height, s.boxes, s.labels)
                                  for s, k in zip(frames.samples[4:6], (9, 10))], name="namesakes")
    assert check_datasets({"train": train, "other": namesakes})["tiles_across"] == []
    # another aspect ratio under the same id is not that photo either
    wide = DetectionDataset([Sample(frames.samples[4].image_id, None, np.zeros((128, 256, 3), np.uint8), 256, 128,
                                    frames.samples[4].boxes, frames.samples[4].labels)], name="wide")
    assert check_datasets({"train": train, "wide": wide})["tiles_across"] == []


def test_tiles_of_one_photo_on_both_sides_leak_where_they_share_pixels(frames):
    from agrinav.perception.data.tiles import parse_tiles, tile_dataset

    photo = DetectionDataset(frames.samples[:1], name="photo")
    for grid, pairs in (("2x2@0.5", 4), ("2x2@0", 0)):  # without overlap no pixels to compare
        tiles = tile_dataset(photo, parse_tiles(grid))
        top, bottom = tiles.subset([0, 1], name="top"), tiles.subset([2, 3], name="bottom")
        found = check_datasets({"top": top, "bottom": bottom})["tiles_across"]
        assert len(found) == pairs and all(p["kind"] == "tiles_of_one_photo" for p in found)
    other = tile_dataset(DetectionDataset(frames.samples[1:2], name="other"), parse_tiles("2x2@0.5"))
    assert check_datasets({"top": top, "other": other})["tiles_across"] == []


def test_check_command_reports_tiles_across_sets(frames, tmp_path, capsys):
    write_voc(DetectionDataset(frames.samples[:3], name="a"), tmp_path / "a")
    write_voc(DetectionDataset(frames.samples[2:5], name="b"), tmp_path / "b")
    specs = [f"tiles:2x2:voc:{tmp_path / 'a'}", f"voc:{tmp_path / 'b'}"]
    assert data_main(["check", *specs, "--out", str(tmp_path / "chk"), "-q"]) == 0
    out = capsys.readouterr().out
    assert "across sets: 0 near-duplicate pairs" in out
    assert "across sets: 4 pairs of a tile and the image of another set it was cut from, 0 pairs of tiles" in out
    assert "is cut from" in out
    report = json.loads((tmp_path / "chk" / "check.json").read_text())
    assert report["tiles"] == {specs[0]: {"tiles": 12, "photo_elsewhere": 4}}  # photo 2's tiles only
    assert f"{specs[0]}: 12 tiles, 4 of them naming a photo another set holds" in out
    assert {p["photo"] for p in report["tiles_across"]} == {frames.samples[2].image_id}
    assert all("[tile " in p["a"] and p["b"].endswith(".png") for p in report["tiles_across"])
    assert data_main(["check", *specs, "--strict", "-q"]) == 1


def test_featureless_crops_of_namesakes_are_no_leak_and_resolutions_do_not_hide_one(frames):
    from agrinav.perception.data.tiles import parse_tiles, tile_dataset

    def with_white_sky(k):  # another photo under one name, its top half blown out
        img = frames.load_image(k).copy()
        img[:64] = 255
        s = frames.samples[0]
        return Sample("IMG_0001", None, img, s.width, s.height, s.boxes, s.labels)

    a = tile_dataset(DetectionDataset([with_white_sky(0)], name="a"), parse_tiles("2x2@0.5"))
    b = tile_dataset(DetectionDataset([with_white_sky(1)], name="b"), parse_tiles("2x2@0.5"))
    assert check_datasets({"a": a, "b": b})["tiles_across"] == []  # the white crops would hash alike
    photo = DetectionDataset([with_white_sky(0)], name="photo")
    assert check_datasets({"a": a, "photo2": DetectionDataset([with_white_sky(1)], name="p2")})["tiles_across"] == []
    # the same photo at half size, tiled: its tiles still meet the full-size ones
    half = photo.samples[0]
    small = Sample(half.image_id, None, jpeg_half(half.image), 64, 64, half.boxes / 2, half.labels)
    c = tile_dataset(DetectionDataset([small], name="small"), parse_tiles("2x2@0.5"))
    found = check_datasets({"a": a, "c": c})["tiles_across"]
    assert found and all(p["kind"] == "tiles_of_one_photo" for p in found)


def test_one_set_under_two_spellings_is_refused_and_its_tiles_are_not(frames, tmp_path, capsys):
    write_voc(DetectionDataset(frames.samples[:3], name="a"), tmp_path / "a")
    with pytest.raises(SystemExit):
        data_main(["check", f"voc:{tmp_path / 'a'}", f"voc:{tmp_path / 'a'}/", "-q"])
    assert "hold the same 3 image files: each image would be its own leak; give each set once" in capsys.readouterr().err
    (tmp_path / "sub").mkdir()
    with pytest.raises(SystemExit):  # a path through another folder is the same files too
        data_main(["check", f"voc:{tmp_path / 'a'}", f"voc:{tmp_path / 'sub'}/../a", "-q"])
    import shutil

    shutil.make_archive(str(tmp_path / "a"), "zip", tmp_path / "a")  # a zip is read into a fresh copy each time
    with pytest.raises(SystemExit):
        data_main(["check", f"voc:{tmp_path / 'a.zip'}", f"voc:{tmp_path / 'sub'}/../a.zip", "-q"])
    # the set and its own tiles are different images: checked, and the tiles found in it
    assert data_main(["check", f"voc:{tmp_path / 'a'}", f"tiles:2x2:voc:{tmp_path / 'a'}", "-q"]) == 0
    assert "12 pairs of a tile and the image of another set it was cut from" in capsys.readouterr().out
