"""Ranking frames for labelling: ``agrinav detect --rank`` and ``labelling_rank`` in ``agrinav eval``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agrinav.perception import cli
from agrinav.perception.evaluate import labelling_rank
from agrinav.perception.uncertainty import binary_entropy, frame_uncertainty, rank_rows


def test_binary_entropy_in_bits():
    h = binary_entropy([0.0, 0.5, 0.99, 1.0, 0.25])
    assert h[0] == 0.0 and h[1] == pytest.approx(1.0) and h[3] == 0.0
    assert h[2] == pytest.approx(-(0.99 * np.log2(0.99) + 0.01 * np.log2(0.01)))  # 0.081
    assert h[4] == pytest.approx(binary_entropy([0.75])[0])  # symmetric


def test_frame_uncertainty_counts_unsure_boxes_and_weed_boxes_with_a_rice_twin():
    boxes = [[0, 0, 10, 10], [0, 0, 10, 9], [20, 20, 30, 30], [50, 50, 60, 60]]
    u = frame_uncertainty(boxes, [0.9, 0.3, 0.5, 0.2], [1, 2, 2, 1])
    assert u["twins"] == 1  # the rice and the weed box on the first plant; the others stand alone
    assert u["unsure"] == 2 and u["detections"] == 4
    assert u["uncertainty"] == pytest.approx(round(float(binary_entropy([0.9, 0.3, 0.5, 0.2]).sum()), 4))
    assert frame_uncertainty(np.zeros((0, 4)), [], []) == {"uncertainty": 0.0, "unsure": 0, "twins": 0,
                                                         "detections": 0}
    # one weed box on two rice boxes is one weed box with a twin, not two
    assert frame_uncertainty([[0, 0, 10, 10]] * 3 + [[30, 30, 40, 40]], [0.9] * 4, [2, 1, 1, 2])["twins"] == 1


def test_rank_rows_most_uncertain_first_then_twins():
    docs = [{"image": f"f{i}.png", "outputs": [f"f{i}.json", f"f{i}_det.png"],
             "uncertainty": {"uncertainty": u, "unsure": 0, "twins": c, "detections": 1}}
            for i, (u, c) in enumerate([(1.0, 0), (3.0, 0), (1.0, 2), (0.0, 0)])]
    docs.append({"image": "row3.mp4", "video": "row3.mp4", "frame": 30, "outputs": ["row3_f30.json", "x"],
                 "uncertainty": {"uncertainty": 2.0, "unsure": 1, "twins": 0, "detections": 2}})
    rows = rank_rows(docs)
    assert [r["json"] for r in rows] == ["f1.json", "row3_f30.json", "f2.json", "f0.json", "f3.json"]
    assert [r["rank"] for r in rows] == [1, 2, 3, 4, 5] and rows[1]["frame"] == 30 and rows[1]["image"] == "row3.mp4"


def test_labelling_rank_against_a_known_order():
    # errors grow with uncertainty: Spearman 1; the top 10 % (1 of 10 frames) hold 9 of the 45 errors,
    # which is also the most any order could put there
    rows = [{"other_class_only": 0, "loose_only": 0, "missed": 0, "false_detections": e, "uncertainty": e / 2,
             "detections": 5} for e in range(10)]
    r = labelling_rank(rows)
    assert r["spearman"] == pytest.approx(1.0) and r["errors_in_top"] == pytest.approx(9 / 45)
    assert r["best"] == pytest.approx(9 / 45) and (r["top_frames"], r["top"], r["frames"]) == (1, 0.1, 10)
    # every frame has the same number of detections: that ranking ranks nothing
    assert r["by_detections"] == {"spearman": None, "errors_in_top": None}
    rows.reverse()
    for row, u in zip(rows, range(10)):
        row["uncertainty"] = u  # now the most uncertain frames hold the fewest errors
    r = labelling_rank(rows)
    assert r["spearman"] == pytest.approx(-1.0) and r["errors_in_top"] == 0.0 and r["best"] == pytest.approx(9 / 45)
    # a model that detects nothing: uncertainty 0 everywhere, errors in every frame: nothing ranked, still
    # reported (not dropped as if there were nothing to say)
    for row in rows:
        row["uncertainty"] = 0.0
    r = labelling_rank(rows)
    assert r is not None and r["spearman"] is None and r["errors_in_top"] is None
    assert labelling_rank(rows[:9]) is None  # too few frames to say
    # 15 frames: the top tenth is 2 frames (1.5 rounded up), and top says so
    rows15 = [dict(rows[0], false_detections=e, uncertainty=e) for e in range(15)]
    assert labelling_rank(rows15)["top_frames"] == 2 and labelling_rank(rows15)["top"] == pytest.approx(2 / 15, abs=1e-4)


def test_eval_prints_the_labelling_rank(tmp_path, capsys):
    """The bundled model on 10 small synthetic frames (a tiny untrained one scores every box alike, which
    ranks nothing): the figures are in metrics.json and on the summary line."""
    out = tmp_path / "e"
    assert cli.main(["eval", "--model", "bundled", "--dataset", "synthetic:999:10:128", "--out", str(out),
                     "-q", "--draw", "0"]) == 0
    lr = json.loads((out / "metrics.json").read_text())["labelling_rank"]
    assert lr["frames"] == 10 and lr["top_frames"] == 1 and 0 <= lr["errors_in_top"] <= lr["best"] <= 1
    assert -1 <= lr["spearman"] <= 1
    assert f"the 1 most uncertain of 10 frames hold {100 * lr['errors_in_top']:.1f} %" in capsys.readouterr().out


def test_detect_rank_writes_rank_csv_and_a_rerun_without_it_removes_it(tmp_path, capsys):
    """The bundled model on three synthetic frames of different crowding: rank.csv orders them by their
    uncertainty, and each row carries what the frame's JSON says."""
    from PIL import Image

    from agrinav.perception.data import open_dataset

    ds = open_dataset("synthetic:999:3:128")
    for i in range(3):
        Image.fromarray(ds.load_image(i)).save(tmp_path / f"f{i}.png")
    out = tmp_path / "out"
    frames = [str(tmp_path / f"f{i}.png") for i in range(3)]
    assert cli.main(["detect", *frames, "--model", "bundled", "--out", str(out), "--rank", "-q"]) == 0
    assert "to label first" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "rank.csv").open()))
    assert len(rows) == 3 and [int(r["rank"]) for r in rows] == [1, 2, 3]
    by_frame = {Path(r["image"]).name: float(r["uncertainty"]) for r in rows}
    assert len(set(by_frame.values())) == 3  # three different frames, three different figures
    docs = {Path(d["image"]).name: d for d in json.loads((out / "detections.json").read_text())}
    expected = sorted(docs, key=lambda n: -docs[n]["uncertainty"]["uncertainty"])
    assert [Path(r["image"]).name for r in rows] == expected
    for r in rows:  # each frame's JSON holds the figures its row shows
        doc = json.loads((out / r["json"]).read_text())
        assert doc["uncertainty"]["uncertainty"] == pytest.approx(float(r["uncertainty"]))
        assert doc["uncertainty"]["uncertainty"] == pytest.approx(float(binary_entropy(doc["scores"]).sum()), abs=1e-3)
        assert doc["uncertainty"]["detections"] == len(doc["scores"]) == int(r["detections"])
    assert cli.main(["detect", frames[0], "--model", "bundled", "--out", str(out), "-q"]) == 0
    assert not (out / "rank.csv").exists() and "uncertainty" not in json.loads((out / "f0.json").read_text())
