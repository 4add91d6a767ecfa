"""Per-box outcomes, per-detection kinds, and the drawn worst images of ``agrinav eval --draw``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agrinav.perception import cli
from agrinav.perception.evaluate import box_outcomes, detection_kinds, error_count, error_shares
from agrinav.perception.review import GT_STYLE, _wrapped, count_lines, draw_review, worst_rows


def image_case():
    """One 200 x 100 image: four rice plants and one weed, a hand-made detection for each outcome."""
    g = {"image_id": "a", "width": 200, "height": 100,
         "boxes": np.array([[10, 10, 40, 40],     # rice found
                            [50, 10, 80, 40],     # rice only as weed
                            [90, 10, 120, 40],    # rice only loosely
                            [130, 10, 160, 40],   # rice missed
                            [10, 60, 40, 90]], float),  # weed found, twice
         "labels": np.array([1, 1, 1, 1, 2])}
    p = {"image_id": "a",
         "boxes": np.array([[10, 60, 40, 92],     # weed, second best: a duplicate
                            [10, 10, 40, 41],     # rice, true
                            [50, 10, 80, 40],     # weed on the rice plant
                            [90, 10, 110, 30],    # rice, loose (IoU 0.44)
                            [10, 60, 40, 90],     # weed, true (the best score)
                            [170, 60, 195, 90],   # weed on nothing
                            [130, 10, 160, 40]], float),  # rice on the missed plant, below the floor
         "scores": np.array([0.5, 0.9, 0.6, 0.7, 0.95, 0.3, 0.1]),
         "labels": np.array([2, 1, 2, 1, 2, 2, 1])}
    return g, p


def test_box_outcomes_name_each_plants_fate_and_error_shares_counts_them():
    g, p = image_case()
    out = box_outcomes(g, p)  # the deployment floors: rice 0.25, weed 0.15
    assert list(out) == ["right_class", "other_class_only", "loose_only", "missed", "right_class"]
    # with no floor the rice box on the fourth plant counts
    assert box_outcomes(g, p, min_score=0.0)[3] == "right_class"
    assert list(box_outcomes(g, None)) == ["missed"] * 5
    shares = error_shares([g], [p])
    assert shares["rice"]["boxes"] == 4 and shares["rice"]["other_class_only"] == pytest.approx(0.25)
    assert shares["weed"]["right_class"] == pytest.approx(1.0)


def test_detection_kinds_keep_the_given_order():
    g, p = image_case()
    labels, scores, boxes, kinds = detection_kinds(g, p)
    # the rice box at 0.1 is under its floor and left out; the others keep their order
    assert list(scores) == [0.5, 0.9, 0.6, 0.7, 0.95, 0.3]
    assert list(kinds) == ["duplicate", "true", "other_class", "loose", "true", "background"]
    assert np.array_equal(boxes, p["boxes"][:6]) and np.array_equal(labels, p["labels"][:6])
    assert len(detection_kinds(g, None)[3]) == 0


def row(**kw):
    base = {"other_class_only": 0, "loose_only": 0, "missed": 0, "false_detections": 0, "rice_only_as_weed": 0}
    return {**base, **kw}


def test_worst_rows_rank_by_errors_then_rice_seen_only_as_weed():
    rows = [row(missed=1), row(), row(false_detections=3), row(other_class_only=1, rice_only_as_weed=1),
            row(loose_only=2, missed=1)]
    assert error_count(rows[4]) == 3
    # 2 and 4 tie at 3 errors (the earlier first); 3 and 0 tie at 1 (rice only as weed first); 1 has none
    assert worst_rows(rows, 10) == [2, 4, 3, 0]
    assert worst_rows(rows, 2) == [2, 4]
    assert worst_rows(rows, 0) == []


def test_draw_review_marks_each_outcome_in_its_colour():
    g, p = image_case()
    image = np.full((100, 200, 3), 60, np.uint8)
    out = draw_review(image, g, p, {1: 0.25, 2: 0.15}, title="t")
    f = 768 / 200  # a small frame is enlarged to a 768-px long side
    assert out.shape[1] == 768 and out.shape[0] > round(100 * f)  # the legend under it
    drawn = out[:round(100 * f)]

    def has_colour_near(x, y, rgb, r=4):
        x, y = round(x * f), round(y * f)
        patch = drawn[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].reshape(-1, 3).astype(int)
        return bool((np.abs(patch - np.array(rgb)).sum(axis=1) < 30).any())

    # the missed plant's left edge in magenta, the rice seen only as weed in orange; the found weed's edge
    # white; the dashes leave gaps, so look along a stretch of each edge
    for (x, y0, y1), key in (((130, 12, 38), "missed"), ((50, 12, 38), "other_class_only"),
                             ((10, 62, 88), "right_class")):
        assert any(has_colour_near(x, y, GT_STYLE[key][0]) for y in range(y0, y1, 2)), key
    # a found plant gets no outcome colour
    assert not any(has_colour_near(10, y, GT_STYLE["missed"][0]) for y in range(12, 38, 2))


def test_eval_draws_the_worst_images_and_lists_them(confident_model, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "e"
    assert cli.main(["eval", "--model", str(confident_model), "--dataset", "synthetic:5:3:96", "--out", str(out),
                     "-q", "--draw", "2"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    files = sorted(q.name for q in (out / "worst").iterdir())
    assert len(files) == 2 and files[0].startswith("01_") and files[1].startswith("02_")
    assert m["worst_images"] == [f"worst/{n}" for n in files]
    assert Image.open(out / "worst" / files[0]).size[0] == 768
    assert "the 2 images with the most errors" in capsys.readouterr().out
    # the first one drawn is the image per_image.csv counts the most errors for
    import csv

    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert all(float(r["uncertainty"]) >= 0 for r in rows) and m["labelling_rank"] is None  # 3 frames: too few
    worst = rows[worst_rows(rows, 1)[0]]
    assert files[0] == "01_" + worst["image_id"].split(":", 1)[1] + ".png"
    # an earlier run's drawing ranked past 99 goes too, and a file of the user's stays
    (out / "worst" / "100_old.png").write_bytes(b"x")
    (out / "worst" / "notes.txt").write_text("mine")
    # a rerun with --draw 0 leaves no drawing of the earlier run behind
    assert cli.main(["eval", "--model", str(confident_model), "--dataset", "synthetic:5:3:96", "--out", str(out),
                     "-q", "--draw", "0"]) == 0
    assert [q.name for q in (out / "worst").iterdir()] == ["notes.txt"]
    assert "worst_images" not in json.loads((out / "metrics.json").read_text())
    with pytest.raises(SystemExit) as e:
        cli.main(["eval", "--model", str(confident_model), "--dataset", "synthetic:5:3:96", "--out", str(out),
                  "--draw", "-1"])
    assert e.value.code == 2
    # a file where worst/ would go is refused before any work, and names the option
    blocked = tmp_path / "b"
    blocked.mkdir()
    (blocked / "worst").write_text("x")
    capsys.readouterr()
    assert cli.main(["eval", "--model", str(confident_model), "--dataset", "synthetic:5:3:96", "--out", str(blocked),
                     "-q"]) != 0
    assert "--draw" in capsys.readouterr().err and not (blocked / "metrics.json").exists()


def test_the_legend_counts_as_per_image_csv_does():
    """Detections on a difficult box are neither true nor errors, in the legend as in per_image.csv."""
    from agrinav.perception.evaluate import difficult_flags, per_image_rows

    g, p = image_case()
    g["difficult"] = np.array([False, False, False, False, True])  # the weed: its two boxes now sit on it
    kinds = detection_kinds(g, p)[3]
    lines = count_lines(box_outcomes(g, p), difficult_flags(g), kinds)
    assert lines == ["plants 4: 1 found; 1 only as the other class, 1 only loose, 1 missed; 1 difficult",
                     "detections 6: 1 true, 2 on a difficult box, 3 not"]
    row = per_image_rows([g], [p])[0]
    assert row["false_detections"] == 3 and error_count(row) == 3 + 3


def test_legend_lines_wrap_to_the_image_width():
    long = "#1 " + "/very/long/path" * 12 + " 45 errors at the spec call's floors"
    lines = _wrapped([long, "short"], 400, 0.4)
    assert len(lines) >= 3 and lines[-1] == "short"
    import cv2

    # every wrapped line fits, except a single word longer than the width, which keeps a line of its own
    for text in lines:
        fits = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0] <= 400 - 12
        assert fits or " " not in text.strip()
