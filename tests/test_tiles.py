"""Tiles of large images: the ``tiles:GRID:SPEC`` datasets, and tiled inference merged onto the image."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agrinav.perception.data import DatasetError, DetectionDataset, Sample, open_dataset, write_coco, write_voc
from agrinav.perception.data.splits import split_indices, with_tile_groups
from agrinav.perception.data.tiles import (TileGrid, parse_tiles, tile_dataset, tile_origin, tile_sample, tile_source,
                                          tile_windows)
from agrinav.perception.tiling import (edge_margin, inner_edge_boxes, merge_predictions, merge_tile_detections,
                                      tiled_images)


def test_parse_tiles_forms_and_errors():
    assert parse_tiles("2x2") == TileGrid(cols=2, rows=2, overlap=0.2)
    assert parse_tiles("3X2@0.25") == TileGrid(cols=3, rows=2, overlap=0.25)
    assert parse_tiles("640px") == TileGrid(size=640, overlap=0.2)
    assert str(parse_tiles("640px@0.3")) == "640px@0.3" and str(parse_tiles("2x2")) == "2x2"
    for bad, why in [("2", "COLSxROWS"), ("2x2@x", "not a number"), ("2x2@0.95", "[0, 0.9]"),
                     ("0x2", "1..64"), ("16px", "too small")]:
        with pytest.raises(ValueError, match=why.replace("[", r"\[").replace("]", r"\]")):
            parse_tiles(bad)


@pytest.mark.parametrize("w,h,grid", [(1296, 966, "2x2"), (1296, 966, "3x2@0.25"), (1296, 966, "640px"),
                                      (100, 50, "3x1@0"), (300, 200, "512px"), (257, 255, "2x3@0.5")])
def test_tile_windows_cover_the_image_with_the_overlap(w, h, grid):
    g = parse_tiles(grid)
    win = tile_windows(w, h, g)
    xs = sorted({(a, c) for a, _, c, _ in win})
    ys = sorted({(b, d) for _, b, _, d in win})
    assert xs[0][0] == 0 and xs[-1][1] == w and ys[0][0] == 0 and ys[-1][1] == h
    for spans, side in ((xs, w), (ys, h)):
        for (a0, a1), (b0, b1) in zip(spans, spans[1:]):
            assert b0 <= a1, "a gap between tiles"
            assert a1 - b0 >= int(g.overlap * (a1 - a0)) - 1, "less overlap than asked"
        if g.size:
            assert all(b - a == min(g.size, side) for a, b in spans)
    if g.cols:
        assert len(xs) == g.cols and len(ys) == g.rows and len(win) == g.cols * g.rows
    mask = np.zeros((h, w), bool)
    for x0, y0, x1, y1 in win:
        mask[y0:y1, x0:x1] = True
    assert mask.all()


def _sample(image=None, boxes=((10, 10, 30, 30),), labels=(2,), w=200, h=100, **kw):
    return Sample(image_id="img", path=None, image=image, width=w, height=h, boxes=np.array(boxes, np.float32),
                  labels=np.array(labels), **kw)


def test_tile_sample_clips_shifts_and_marks_cut_boxes_difficult():
    img = np.random.default_rng(0).integers(0, 255, (100, 200, 3), np.uint8)
    boxes = [(110, 10, 130, 30),   # wholly inside the tile (100, 0, 200, 100)
             (90, 40, 110, 60),    # half inside: an ordinary box (visible 0.5)
             (94, 40, 104, 50),    # 40 % inside: difficult
             (99.5, 70, 120, 90),  # all but half a pixel inside
             (40, 10, 100.5, 30),  # a 0.5-px sliver inside: dropped
             (0, 0, 50, 50)]       # outside
    s = _sample(img, boxes, [2, 1, 2, 1, 2, 1], meta={"box_kinds": list("abcdef"),
                                                      "box_truncation": [0.0, 0.3, 0.0, 0.0, 0.0, 0.0],
                                                      "rows_px": [[[100.0, 0.0], [150.0, 100.0]]]})
    t = tile_sample(s, (100, 0, 200, 100))
    np.testing.assert_allclose(t.boxes, [[10, 10, 30, 30], [0, 40, 10, 60], [0, 40, 4, 50], [0, 70, 20, 90]])
    assert list(t.labels) == [2, 1, 2, 1] and list(t.difficult) == [False, False, True, False]
    assert t.meta["box_kinds"] == list("abcd")
    # the share of the plant out of view compounds: 0.3 out of the photo, then half of the rest out of the tile
    assert t.meta["box_truncation"] == [0.0, 0.65, 0.6, 0.024]  # the last: 0.5 of its 20.5 px left outside
    assert t.meta["rows_px"] == [[[0.0, 0.0], [50.0, 100.0]]]  # the crop-row line in the tile's pixels
    assert (t.width, t.height) == (100, 100) and np.array_equal(t.image, img[:, 100:])
    assert t.meta["tile"] == {"of": "img", "cut": [100, 0, 200, 100], "photo_size": [200, 100]}  # no window to read
    assert tile_source(t) == "img" and tile_source(s) is None and t.image_id == "img_x100_y0"


def test_a_difficult_box_stays_difficult_in_its_tile():
    s = _sample(np.zeros((100, 200, 3), np.uint8), difficult=np.array([True]))
    assert list(tile_sample(s, (0, 0, 100, 100)).difficult) == [True]


def test_tiles_spec_reads_files_lazily_as_their_windows(tmp_path):
    syn = open_dataset("synthetic:3:2:128")
    write_voc(syn, tmp_path / "voc")
    whole = open_dataset(f"voc:{tmp_path / 'voc'}")
    tiles = open_dataset(f"tiles:2x2@0.25:voc:{tmp_path / 'voc'}")
    assert tiles.name == f"tiles:2x2@0.25:voc:{tmp_path / 'voc'}"
    assert all(s.image is None and s.path is not None for s in tiles.samples)  # nothing decoded yet
    by_id = {s.image_id: i for i, s in enumerate(whole.samples)}
    for i, t in enumerate(tiles.samples):
        x0, y0, x1, y1 = t.window
        full = whole.load_image(by_id[tile_source(t)])
        assert np.array_equal(tiles.load_image(i), full[y0:y1, x0:x1])
        assert t.source == f"{t.path} [tile {x0},{y0}-{x1},{y1}]"  # what per-image reports name
    # written out, a tile is its own pixels, and it reads back as an image of the tile's size
    write_voc(tiles, tmp_path / "tiles_voc")
    write_coco(tiles, tmp_path / "tiles_coco" / "annotations.json")
    by_tile = {t.image_id: i for i, t in enumerate(tiles.samples)}
    for spec in (f"voc:{tmp_path / 'tiles_voc'}", f"coco:{tmp_path / 'tiles_coco'}"):
        back = open_dataset(spec)
        assert len(back) == sum(1 for t in tiles.samples if len(t.boxes))
        for i, b in enumerate(back.samples):
            assert b.window is None and tile_source(b) == tile_source(tiles.samples[by_tile[b.image_id]])
            assert np.array_equal(back.load_image(i), tiles.load_image(by_tile[b.image_id]))
    first = tiles.samples[0]
    assert first.path != tiles.samples[-1].path  # the file read last stays decoded for its next tile
    first.path.unlink()  # a file gone since the set was opened: reading its tile names it
    with pytest.raises(DatasetError, match="image file not found") as e:
        tiles.load_image(0)
    assert e.value.file == str(first.path)


def test_tiles_spec_errors_name_the_spec():
    for spec, why in [("tiles:2x2", "tiles:GRID:SPEC"), ("tiles:2y2:synthetic:1:2", "tiles:2y2:synthetic:1:2"),
                      ("tiles:2x2:nope:x", "unknown dataset kind")]:
        with pytest.raises(DatasetError, match=why):
            open_dataset(spec)


def test_empty_tiles_are_left_out_unless_kept_as_the_readers_do():
    s = _sample(np.zeros((100, 200, 3), np.uint8), boxes=[(10, 10, 30, 30)])
    ds = DetectionDataset([s])
    assert len(tile_dataset(ds, parse_tiles("2x1@0"))) == 2
    kept = tile_dataset(ds, parse_tiles("2x1@0"), keep_empty=False)
    assert [t.image_id for t in kept.samples] == ["img_x0_y0"] and ds.report.counts["no_valid_box"] == 1


def test_the_tiles_of_one_image_share_a_split():
    ds = tile_dataset(open_dataset("synthetic:4:12:96"), parse_tiles("2x2"))
    for groups in (None, [i % 3 for i in range(len(ds))]):
        parts = split_indices(ds, (0.5, 0.25, 0.25), seed=1, groups=groups)
        sources = [{tile_source(ds.samples[i]) for i in p} for p in parts]
        assert not (sources[0] & sources[1]) and not (sources[0] & sources[2]) and not (sources[1] & sources[2])
        assert sum(len(p) for p in parts) == len(ds)
    # the given groups are joined to the tile groups, not replaced: one group holds the last tile of image 0
    # and the first of image 1, so all eight of their tiles share a group, and image 2's do not
    given = list(range(len(ds)))
    given[4] = given[3]
    g = with_tile_groups(ds, given)
    assert len({g[i] for i in range(8)}) == 1 and g[8] != g[0] and len({g[i] for i in range(8, 12)}) == 1
    assert with_tile_groups(open_dataset("synthetic:4:3:96"), None) is None


def test_inner_edges_only():
    boxes = np.array([[0, 0, 10, 10], [49, 5, 60, 15], [90, 90, 100, 100], [20, 20, 30, 30]], float)
    # window (0, 0, 50, 100) of a 100 x 100 image: only its right edge (x = 50) is inner
    assert list(inner_edge_boxes(boxes, (0, 0, 50, 100), 100, 100)) == [False, True, True, False]
    assert not inner_edge_boxes(boxes, (0, 0, 100, 100), 100, 100).any()


def test_the_edge_margin_is_in_pixels_of_the_network_input():
    assert edge_margin((0, 0, 2048, 1024), 512) == pytest.approx(8.0)  # 2 input px = 8 tile px
    assert edge_margin((0, 0, 2048, 1024), (256, 1024)) == pytest.approx(8.0)  # (h, w): the larger downscale
    assert edge_margin((0, 0, 100, 100), 512) == 2.0 and edge_margin((0, 0, 4000, 4000), None) == 2.0
    # a piece ending 5 px short of the inner edge x = 2048 of a 2048-px tile: cut at a 512-px input,
    # where the tile's 5 px are 1.25 input px; the next tile's whole box covers it, so it goes
    piece = {"boxes": [[1900, 100, 2043, 300]], "scores": [0.9], "labels": [2]}
    whole = {"boxes": [[1900 - 1500, 100, 2200 - 1500, 300]], "scores": [0.8], "labels": [2]}
    parts = [(piece, (0, 0, 2048, 2048)), (whole, (1500, 0, 3548, 2048))]
    # a margin of 2 image px keeps the piece, and its higher score then suppresses the whole box (IoU 0.48)
    assert merge_tile_detections(parts, 3548, 2048, 0.45, 100)["boxes"].tolist() == [[1900, 100, 2043, 300]]
    m = merge_tile_detections(parts, 3548, 2048, 0.45, 100, input_size=512)
    assert m["boxes"].tolist() == [[1900, 100, 2200, 300]]


def test_cut_pieces_are_written_as_truncated(tmp_path):
    s = _sample(np.zeros((100, 200, 3), np.uint8), boxes=[(90, 40, 110, 60), (120, 10, 130, 20)], labels=[2, 1])
    t = tile_sample(s, (100, 0, 200, 100))
    assert t.meta["box_truncation"] == [0.5, 0.0]
    write_voc(DetectionDataset([t]), tmp_path / "v")
    xml = (tmp_path / "v" / "annotations" / f"{t.image_id}.xml").read_text()
    assert xml.count("<truncated>1</truncated>") == 1 and xml.count("<truncated>0</truncated>") == 1


def test_merge_moves_drops_cut_boxes_and_suppresses_duplicates():
    # a 100 x 60 image in two tiles (0-60, 40-100); a plant at x 45-55 lies whole in both; a plant at 55-70
    # is cut by the first tile's inner edge (x = 60); a third lies at 80-95 in the second tile only
    left = {"boxes": [[45, 10, 55, 20], [55, 30, 60, 40]], "scores": [0.9, 0.8], "labels": [2, 1], "num_candidates": 7}
    right = {"boxes": [[5, 10, 15, 20], [15, 30, 30, 40], [40, 5, 55, 25]], "scores": [0.7, 0.6, 0.5],
             "labels": [2, 1, 2], "num_candidates": 9}
    m = merge_tile_detections([(left, (0, 0, 60, 60)), (right, (40, 0, 100, 60))], 100, 60, 0.45, 100)
    np.testing.assert_allclose(m["boxes"], [[45, 10, 55, 20], [55, 30, 70, 40], [80, 5, 95, 25]])
    assert list(m["scores"]) == [0.9, 0.6, 0.5] and list(m["labels"]) == [2, 1, 2] and m["num_candidates"] == 9
    # the cap keeps the highest scores; NMS is class-wise: a rice box on the weed box stays
    whole = {"boxes": [[45, 10, 55, 20]], "scores": [0.95], "labels": [1]}
    m = merge_tile_detections([(left, (0, 0, 60, 60)), (right, (40, 0, 100, 60)), (whole, (0, 0, 100, 60))],
                              100, 60, 0.45, 2)
    assert list(m["scores"]) == [0.95, 0.9] and list(m["labels"]) == [1, 2]
    empty = merge_tile_detections([], 10, 10, 0.45, 100)
    assert empty["boxes"].shape == (0, 4) and "num_candidates" not in empty


def _square_finder(images, min_area: int = 0):
    """A 'detector' for tests: every bright blob of the (normalised) input of at least ``min_area`` input
    pixels as a weed box, score 0.9 (a small plant is missed in the whole frame, found in an enlarged tile)."""
    import torch
    from scipy import ndimage

    out = []
    for im in images:
        lab, n = ndimage.label(im[0].numpy() > 1.0)
        b = [[s[1].start, s[0].start, s[1].stop, s[0].stop] for s in ndimage.find_objects(lab)]
        b = [x for x in b if (x[2] - x[0]) * (x[3] - x[1]) >= min_area]
        out.append({"boxes": torch.tensor(b, dtype=torch.float32).reshape(-1, 4),
                    "scores": torch.full((len(b),), 0.9), "labels": torch.full((len(b),), 2, dtype=torch.int64)})
    return out


def _tiled_boxes(plants, grid, whole, min_area=0, size=(120, 200)):
    from agrinav.perception.evaluate import predict_datasets

    img = np.zeros((*size, 3), np.uint8)
    for x0, y0, x1, y1 in plants:
        img[y0:y1, x0:x1] = 255
    ds = DetectionDataset([_sample(img, plants, [2] * len(plants), w=size[1], h=size[0])])
    preds = predict_datasets(lambda x: _square_finder(x, min_area), [ds], size, tiles=parse_tiles(grid),
                             merges=[(0.45, 100)], whole_frame=whole)
    assert [p["image_id"] for p in preds] == ["0:img"]
    return sorted(map(tuple, np.round(preds[0]["boxes"]).astype(int).tolist()))


def test_tiled_prediction_puts_a_plant_cut_by_a_tile_edge_back_once():
    # 2x2@0.3 on 200 x 120: tiles x (0, 118) and (82, 200), y (0, 71) and (49, 120)
    across = (105, 30, 125, 40)  # cut by the left tiles' edge x = 118, whole in the right tiles
    larger = (70, 85, 130, 100)  # wider than the 36-px overlap: cut in every tile
    assert _tiled_boxes([across, larger], "2x2@0.3", whole=True) == sorted([across, larger])
    # without the whole frame the wide plant stays as its pieces (NMS keeps one of the two, IoU 0.6)
    got = _tiled_boxes([across, larger], "2x2@0.3", whole=False)
    assert across in got and len(got) == 2 and larger not in got


def test_a_piece_stays_when_no_other_part_saw_the_plant_whole():
    # a small plant across the seam x = 100 of a 2x2@0 grid (tiles of 100 x 60, enlarged 2x): too small
    # for the 'detector' in the whole frame (40 px < 50) but found in each enlarged half (80 px): both
    # pieces stay, none is dropped for a whole box nobody detected
    plant = (95, 20, 105, 24)
    assert _tiled_boxes([plant], "2x2@0", whole=True, min_area=50) == [(95, 20, 100, 24), (100, 20, 105, 24)]
    # found whole in the whole frame as well: that box replaces the pieces
    assert _tiled_boxes([plant], "2x2@0", whole=True) == [plant]


def test_tiled_prediction_puts_every_plant_back_once_where_it_is():
    # (90, 50, 112, 70) lies in the overlap of all four tiles, within 2 px of an inner edge in each
    plants = [(10, 10, 30, 25), (90, 50, 112, 70), (150, 90, 190, 115), (96, 5, 104, 15)]
    for whole in (True, False):
        assert _tiled_boxes(plants, "2x2@0.3", whole) == sorted(plants)


def test_merge_predictions_matches_tiles_to_their_images():
    a = _sample(np.zeros((50, 100, 3), np.uint8), boxes=[], labels=[], w=100, h=50)
    b = Sample(image_id="img", path=None, image=np.zeros((50, 100, 3), np.uint8), width=100, height=50,
               boxes=np.zeros((0, 4)), labels=np.zeros(0))  # the same id: matched by position, not by id
    ds = DetectionDataset([a, b])
    tiled = tiled_images(ds, parse_tiles("2x1@0"))
    assert tiled.image_index == [0, 0, 1, 1] and tiled.windows == [(0, 0, 50, 50), (50, 0, 100, 50)] * 2
    preds = [{"boxes": [[10 + k, 10, 20 + k, 20]], "scores": [0.5], "labels": [2]} for k in range(4)]
    out = merge_predictions(preds, tiled, None, "3", 0.45, 100)
    assert [p["image_id"] for p in out] == ["3:img", "3:img"]
    assert sorted(out[1]["boxes"].tolist()) == [[12, 10, 22, 20], [63, 10, 73, 20]]  # tiles 3 and 4, moved
    assert sorted(out[0]["boxes"].tolist()) == [[10, 10, 20, 20], [61, 10, 71, 20]]


def test_eval_and_detect_with_tiles(tmp_path, confident_model, capsys):
    from PIL import Image

    from agrinav.cli import main

    out = tmp_path / "ev"
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tiles", "2x2", "-q", "--draw", "0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["tiles"] == {"grid": "2x2", "whole_frame": True} and m["num_images"] == 3
    assert "tiles 2x2" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
              "--tiles", "2y2"])
    assert "COLSxROWS" in capsys.readouterr().err
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tiles", "2x2", "--outcomes", "spray", "-q"]) == 2
    assert "runs on whole frames" in capsys.readouterr().err
    img = tmp_path / "f.png"
    Image.fromarray(open_dataset("synthetic:2:1:128").load_image(0)).save(img)
    assert main(["detect", str(img), "--model", str(confident_model), "--out", str(tmp_path / "det"),
                 "--tiles", "2x1", "-q"]) == 0
    doc = json.loads((tmp_path / "det" / "f.json").read_text())
    assert doc["tiles"] == {"grid": "2x1", "whole_frame": True}
    assert main(["detect", str(img), "--model", str(confident_model), "--out", str(tmp_path / "det2"),
                 "--tiles", "2x1", "--no-whole-frame", "--voc", "-q"]) == 0
    pre = open_dataset(f"voc:{tmp_path / 'det2' / 'voc'}", params=__import__("agrinav.perception.data", fromlist=[
        "ReadParams"]).ReadParams(keep_empty=True))
    assert pre.samples[0].meta["source"].endswith("--tiles 2x1 --no-whole-frame")  # the pre-labels say how
    assert main(["detect", str(img), "--model", str(confident_model), "--out", str(tmp_path / "det3"),
                 "--no-whole-frame", "-q"]) == 2
    assert "only applies with --tiles" in capsys.readouterr().err
    # a grid too fine for the image: one line naming the image, for detect and for eval
    assert main(["detect", str(img), "--model", str(confident_model), "--out", str(tmp_path / "det4"),
                 "--tiles", "8x8", "-q"]) == 2
    assert "f.png: --tiles: grid 8x8 on 128 x 128 px gives tiles of" in capsys.readouterr().err
    big = tmp_path / "big.png"  # with --skip-bad the small frame is left out and listed, the large one detected
    Image.fromarray(np.zeros((600, 600, 3), np.uint8)).save(big)
    assert main(["detect", str(img), str(big), "--model", str(confident_model), "--out", str(tmp_path / "det5"),
                 "--tiles", "8x8", "--skip-bad", "-q"]) == 0
    listed = json.loads((tmp_path / "det5" / "skipped.json").read_text())
    assert [x["image"] for x in listed] == [str(img)] and "gives tiles of 20 x 20 px" in listed[0]["problem"]
    assert [d["image"] for d in json.loads((tmp_path / "det5" / "detections.json").read_text())] == [str(big)]
    assert "skipped 1 unreadable" in capsys.readouterr().out
    assert main(["eval", "--model", str(confident_model), "--dataset", "synthetic:2:3:128", "--out", str(out),
                 "--tiles", "8x8", "-q", "--draw", "0"]) == 2
    assert "synth_2_00000: grid 8x8 on 128 x 128 px" in capsys.readouterr().err
    # eval --skip-bad: the image too small for the grid is left out and listed, the large one evaluated
    mixed = DetectionDataset(open_dataset("synthetic:2:1:128").samples + open_dataset("synthetic:3:1:512").samples)
    write_voc(mixed, tmp_path / "mixed")
    assert main(["eval", "--model", str(confident_model), "--dataset", f"voc:{tmp_path / 'mixed'}", "--out",
                 str(tmp_path / "ev2"), "--tiles", "8x8", "-q", "--draw", "0", "--skip-bad"]) == 0
    m = json.loads((tmp_path / "ev2" / "metrics.json").read_text())
    assert m["num_images"] == 1 and len(m["skipped"]) == 1 and m["skipped"][0]["file"].endswith("synth_2_00000.png")
    assert "gives tiles of 20 x 20 px" in m["skipped"][0]["reason"]


def test_the_tile_recipe_and_its_control_differ_only_in_data_and_epochs():
    import dataclasses

    from agrinav.perception.train import load_config, shipped_config

    tiles, whole = (dataclasses.asdict(load_config(shipped_config(n))) for n in ("train_cwfid_tiles", "train_cwfid_whole"))
    assert tiles["data"]["train"] == ["tiles:2x2:cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
    assert whole["data"]["train"] == ["cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
    assert tiles["data"]["ignore_difficult"] and not whole["data"]["ignore_difficult"]
    # the same number of draws: 4 tiles a photo, a quarter of the epochs
    assert (tiles["epochs"], whole["epochs"]) == (10, 40)
    for d in (tiles, whole):
        d["data"].pop("train"), d["data"].pop("ignore_difficult"), d.pop("epochs"), d["eval"].pop("every")
    assert tiles == whole


def test_a_grid_too_fine_for_the_image_is_refused_naming_it():
    with pytest.raises(ValueError, match="tiles of 1 x 1 px"):
        tile_windows(10, 3, parse_tiles("64x3@0"))
    ds = DetectionDataset([_sample(np.zeros((20, 40, 3), np.uint8), w=40, h=20)])
    with pytest.raises(DatasetError, match="img: grid 4x1@0 on its 40 x 20 px gives tiles of 10 x 20 px"):
        tile_dataset(ds, parse_tiles("4x1@0"))
    assert tile_windows(20, 20, parse_tiles("640px")) == [(0, 0, 20, 20)]  # a small image is its one tile
    assert tile_windows(64, 20, parse_tiles("2x1@0")) == [(0, 0, 32, 20), (32, 0, 64, 20)]  # 20: the whole side
    with pytest.raises(ValueError, match="tiles of 31 x 20 px"):
        tile_windows(62, 20, parse_tiles("2x1@0"))


def test_tiles_of_cached_and_of_tiled_samples():
    from agrinav.perception.train import cache_images

    syn = open_dataset("synthetic:5:1:256")
    tiles = tile_dataset(syn, parse_tiles("2x2@0"))  # in memory: 128 x 128 tiles, no window
    cached = cache_images(tiles, 64)  # downscaled copies, as training caches them
    # downscaled, a tile keeps where it lies in its photo (in the photo's pixels), not a window to read
    assert cached.samples[3].meta["tile"] == {"of": syn.samples[0].image_id, "cut": [128, 128, 256, 256],
                                              "photo_size": [256, 256]} and cached.samples[3].window is None
    again = tile_dataset(cached, parse_tiles("2x1@0"))
    assert np.array_equal(again.load_image(1), cached.load_image(0)[:, 32:])
    assert tile_source(again.samples[1]) == syn.samples[0].image_id
    # a tile of a downscaled tile: its place in the photo composes through the scale
    assert tile_origin(again.samples[3]) == (syn.samples[0].image_id, (192, 0, 256, 128), (256, 256))
    assert tile_origin(syn.samples[0]) is None


def test_tile_origin_of_file_tiles_tiles_of_tiles_and_written_tiles(tmp_path):
    syn = open_dataset("synthetic:3:1:128")
    write_voc(syn, tmp_path / "voc")
    tiles = open_dataset(f"tiles:2x2@0:voc:{tmp_path / 'voc'}")
    photo = syn.samples[0].image_id
    assert [tile_origin(t) for t in tiles.samples] == [(photo, w, (128, 128)) for w in tile_windows(128, 128, parse_tiles("2x2@0"))]
    inner = tile_dataset(tiles, parse_tiles("2x2@0"))  # a tile of a file tile: its window is in the file
    assert tile_origin(inner.samples[7]) == (photo, (96, 32, 128, 64), (128, 128)) == (photo, inner.samples[7].window,
                                                                                      (128, 128))
    write_voc(tiles, tmp_path / "tiles_voc")
    back = open_dataset(f"voc:{tmp_path / 'tiles_voc'}")
    by_id = {t.image_id: tile_origin(t) for t in tiles.samples}
    assert back.samples and all(tile_origin(b) == by_id[b.image_id] for b in back.samples)
    # a tile written before `cut` was kept: its file window says where it lies
    old = Sample(image_id="t", path=None, image=np.zeros((8, 8, 3), np.uint8), width=8, height=8,
                 boxes=np.zeros((0, 4), np.float32), labels=np.zeros(0, np.int64),
                 meta={"tiled_from": {"of": "p", "window": [8, 0, 16, 8], "image_size": [16, 8]}})
    assert tile_origin(old) == ("p", (8, 0, 16, 8), (16, 8))


def test_one_decode_per_file_for_its_consecutive_tiles(tmp_path, monkeypatch):
    from agrinav.perception.data import sample as sample_mod

    write_voc(open_dataset("synthetic:3:2:128"), tmp_path / "voc")
    tiles = open_dataset(f"tiles:2x2:voc:{tmp_path / 'voc'}")
    calls = []
    real = sample_mod.read_image_rgb
    monkeypatch.setattr(sample_mod, "read_image_rgb", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    first = tiles.load_image(0)
    first[:] = 0  # the caller's copy: the next tile of the file is not touched
    for i in range(1, len(tiles)):
        tiles.load_image(i)
    assert len(calls) == 2 and tiles.load_image(0).any()


def test_eval_of_a_tiles_dataset_with_tiles_merges_onto_each_tile(tmp_path):
    from agrinav.perception.evaluate import predict_datasets

    img = np.zeros((120, 200, 3), np.uint8)
    img[10:30, 10:30] = 255
    ds = tile_dataset(DetectionDataset([_sample(img, [(10, 10, 30, 30)], [2], w=200, h=120)]), parse_tiles("2x1@0"))
    preds = predict_datasets(_square_finder, [ds], (60, 100), tiles=parse_tiles("2x2@0"), merges=[(0.45, 100)],
                             whole_frame=False)
    assert [p["image_id"] for p in preds] == ["0:img_x0_y0", "0:img_x100_y0"]
    assert np.round(preds[0]["boxes"]).astype(int).tolist() == [[10, 10, 30, 30]] and len(preds[1]["boxes"]) == 0


def test_a_tile_at_its_cap_marks_the_image_at_the_limit():
    from agrinav.perception.evaluate import path_outcomes

    full = {"boxes": [[10 * k, 0, 10 * k + 8, 8] for k in range(3)], "scores": [0.9, 0.8, 0.7], "labels": [2] * 3}
    m = merge_tile_detections([(full, (0, 0, 50, 50)), ({"boxes": [], "scores": [], "labels": []}, (50, 0, 100, 50))],
                              100, 50, 0.45, 3)
    assert m["parts_at_cap"] == 1 and len(m["boxes"]) == 3
    m2 = merge_tile_detections([(full, (0, 0, 50, 50))], 100, 50, 0.45, 5)
    assert m2["parts_at_cap"] == 0
    gts = [{"image_id": f"0:{k}", "width": 100, "height": 50, "boxes": np.zeros((0, 4)),
            "labels": np.zeros(0, np.int64), "difficult": np.zeros(0, bool)} for k in "ab"]
    preds = [{"image_id": "0:a", **merge_tile_detections([(full, (0, 0, 50, 50))], 100, 50, 0.45, 100)},
             {"image_id": "0:b", **{**m2, "parts_at_cap": 1}}]
    assert path_outcomes(gts, preds, "spec")["frames_at_limit"] == 1  # under the spec call's cap of 100 but one tile at it


def test_tiles_of_written_tiles_keep_their_photo():
    t = tile_sample(_sample(np.zeros((100, 200, 3), np.uint8)), (0, 0, 100, 100))
    from agrinav.perception.data.tiles import written_meta

    back = Sample(image_id=t.image_id, path=None, image=t.image, width=100, height=100, boxes=t.boxes,
                  labels=t.labels, meta=written_meta(t.meta))  # as a reader gives a written tile back
    assert back.window is None and tile_source(back) == "img"
    assert {tile_source(x) for x in tile_dataset(DetectionDataset([back]), parse_tiles("2x2")).samples} == {"img"}


def test_a_side_too_short_for_its_columns_is_one_tile():
    assert tile_windows(5, 40, parse_tiles("2x1@0.9")) == [(0, 0, 5, 40)]  # not (0, 5) twice


def test_a_tile_of_a_tile_that_does_not_say_where_it_lies_does_not_guess():
    from agrinav.perception.data.tiles import written_meta

    t = tile_sample(_sample(np.zeros((100, 200, 3), np.uint8)), (100, 0, 200, 100))
    old = dict(written_meta(t.meta))
    old["tiled_from"] = {"of": "img"}  # as written before `cut` was kept, from an in-memory photo
    back = Sample(image_id=t.image_id, path=None, image=t.image, width=100, height=100, boxes=t.boxes,
                  labels=t.labels, meta=old)
    inner = tile_sample(back, (0, 0, 50, 50))
    assert tile_source(inner) == "img" and tile_origin(inner) is None  # not (0, 0, 50, 50) of the photo
