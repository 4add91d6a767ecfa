"""Metrics on hand-made cases, the eval and detect commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.perception import cli
from agrinav.perception.evaluate import box_iou, compute_metrics, ranking_bound, relaxed_overlap, voc_ap


def gt_case():
    """Two images, rice and weed boxes."""
    return [
        {"image_id": "a", "width": 200, "height": 100,
         "boxes": np.array([[10, 10, 50, 60], [100, 20, 160, 80]], float), "labels": np.array([1, 2])},
        {"image_id": "b", "width": 200, "height": 100,
         "boxes": np.array([[20, 30, 70, 90], [120, 10, 190, 70], [5, 5, 25, 25]], float),
         "labels": np.array([1, 1, 2])},
    ]


def as_predictions(gts, shift_frac=0.0, score=0.9):
    out = []
    for g in gts:
        b = g["boxes"].copy()
        w = b[:, 2] - b[:, 0]
        b[:, [0, 2]] += (shift_frac * w)[:, None]
        out.append({"image_id": g["image_id"], "boxes": b, "scores": np.full(len(b), score),
                    "labels": g["labels"].copy()})
    return out


def test_predictions_equal_to_ground_truth_score_one():
    gts = gt_case()
    m = compute_metrics(gts, as_predictions(gts))
    for k in ("AP", "AP50", "AP75", "AP25", "mAP50_voc"):
        assert m[k] == pytest.approx(1.0), k
    for name in ("rice", "weed"):
        assert m["per_class"][name]["AP50"] == pytest.approx(1.0)
        assert m["per_class"][name]["AP50_voc"] == pytest.approx(1.0)
    assert m["per_class"]["rice"]["num_gt"] == 3 and m["per_class"]["weed"]["num_gt"] == 2
    assert m["relaxed"]["fraction_pred_iou25"] == 1.0 and m["relaxed"]["precision50"] == 1.0


def test_ap_by_object_size_uses_cocos_area_ranges():
    gts = gt_case()  # every box 32^2..96^2 px (medium) except the 20 x 20 weed in image b (small)
    preds = as_predictions(gts)
    for p in preds:  # drop the prediction of the small weed
        keep = (p["boxes"][:, 2] - p["boxes"][:, 0]) > 20
        p["boxes"], p["scores"], p["labels"] = p["boxes"][keep], p["scores"][keep], p["labels"][keep]
    m = compute_metrics(gts, preds)
    assert m["by_size"]["small"] == {"AP": pytest.approx(0.0), "AP50": pytest.approx(0.0), "num_gt": 1}
    assert m["by_size"]["medium"]["AP50"] == pytest.approx(1.0) and m["by_size"]["medium"]["num_gt"] == 4
    assert m["by_size"]["large"] == {"AP": None, "AP50": None, "num_gt": 0}
    weed, rice = m["per_class"]["weed"]["by_size"], m["per_class"]["rice"]["by_size"]
    assert weed["small"] == {"AP50": pytest.approx(0.0), "num_gt": 1} and weed["medium"]["AP50"] == pytest.approx(1.0)
    assert rice["small"] == {"AP50": None, "num_gt": 0} and rice["medium"]["num_gt"] == 3
    assert m["per_class"]["weed"]["AP50"] == pytest.approx(0.5, abs=0.02)  # area "all": one of two weeds found
    empty = compute_metrics(gts, [])  # no detections at all: zeros where a size has ground truth
    assert empty["by_size"]["small"]["AP50"] == 0.0 and empty["by_size"]["large"]["AP50"] is None


def test_shifted_boxes_score_lower_and_relaxed_iou_sees_them():
    gts = gt_case()
    # a shift by 0.4 box widths: IoU = 0.6 / 1.4 = 0.43 -> misses at 0.5, hits at 0.25
    m = compute_metrics(gts, as_predictions(gts, shift_frac=0.4))
    assert m["AP50"] == pytest.approx(0.0) and m["mAP50_voc"] == pytest.approx(0.0)
    assert m["AP25"] == pytest.approx(1.0)
    assert m["relaxed"]["fraction_pred_iou25"] == 1.0 and m["relaxed"]["precision50"] == 0.0
    small = compute_metrics(gts, as_predictions(gts, shift_frac=0.1))  # IoU 0.82: AP50 kept, AP75 kept, AP drops
    assert small["AP50"] == pytest.approx(1.0) and small["AP"] < 1.0


def test_wrong_class_false_positive_and_missing_class():
    gts = gt_case()
    preds = as_predictions(gts)
    # an extra high-scoring weed box on empty ground halves nothing but lowers weed precision
    preds[0]["boxes"] = np.vstack([preds[0]["boxes"], [[170, 80, 199, 99]]])
    preds[0]["scores"] = np.append(preds[0]["scores"], 0.99)
    preds[0]["labels"] = np.append(preds[0]["labels"], 2)
    m = compute_metrics(gts, preds)
    assert m["per_class"]["rice"]["AP50"] == pytest.approx(1.0)
    assert 0.3 < m["per_class"]["weed"]["AP50_voc"] < 1.0
    only_rice = [dict(g, boxes=g["boxes"][g["labels"] == 1], labels=g["labels"][g["labels"] == 1]) for g in gts]
    m2 = compute_metrics(only_rice, as_predictions(only_rice))
    assert m2["per_class"]["weed"]["AP50"] is None and m2["AP50"] == pytest.approx(1.0)


def test_no_predictions_is_zero_not_an_error():
    gts = gt_case()
    m = compute_metrics(gts, [{"image_id": g["image_id"], "boxes": np.zeros((0, 4)), "scores": np.zeros(0),
                               "labels": np.zeros(0, int)} for g in gts])
    assert m["AP50"] == 0.0 and m["per_class"]["weed"]["AP50"] == 0.0 and m["relaxed"]["num_pred"] == 0


def test_relaxed_overlap_counts_predictions_above_deploy_thresholds():
    gts = [{"image_id": "a", "width": 100, "height": 100, "boxes": np.array([[0, 0, 40, 40]], float),
            "labels": np.array([1])}]
    preds = [{"image_id": "a", "boxes": np.array([[10, 10, 50, 50], [60, 60, 90, 90], [0, 0, 40, 40]], float),
              "scores": np.array([0.9, 0.9, 0.2]), "labels": np.array([1, 1, 1])}]  # last one under rice 0.25
    r = relaxed_overlap(gts, preds)
    assert r["num_pred"] == 2 and r["fraction_pred_iou25"] == 0.5 and r["precision50"] == 0.0


def test_confidence_spread_of_found_plants():
    gts = gt_case()
    preds = as_predictions(gts)
    preds[0]["scores"] = np.array([0.3, 0.9])  # image a: rice 0.3, weed 0.9
    preds[1]["scores"] = np.array([0.5, 0.7, 0.2])  # image b: rice 0.5 and 0.7, weed 0.2
    preds[1]["boxes"][1] += 60.0  # the 0.7 rice box now misses every plant: not a found plant
    conf = relaxed_overlap(gts, preds)["tp_confidence"]
    assert conf["1"]["num"] == 2 and conf["1"]["min"] == pytest.approx(0.3) and conf["1"]["max"] == pytest.approx(0.5)
    assert conf["1"]["median"] == pytest.approx(0.4)
    assert conf["2"] == {"num": 2, "min": pytest.approx(0.2), "p05": pytest.approx(0.235), "median": pytest.approx(0.55),
                         "p95": pytest.approx(0.865), "max": pytest.approx(0.9)}


def test_operating_points_read_thresholds_off_the_pr_curve():
    from agrinav.perception.evaluate import operating_points

    # 4 plants; detections by score: hit, hit, miss, hit, miss (tied with the one before), hit
    scores = np.array([0.9, 0.8, 0.6, 0.5, 0.3, 0.3])
    tp = np.array([1, 1, 0, 1, 0, 1], bool)
    rec = np.cumsum(tp) / 4
    prec = np.cumsum(tp) / np.arange(1, 7)
    o = operating_points(rec, prec, scores, deployed=0.55)
    assert o["at_deployment"] == {"score": 0.55, "precision": pytest.approx(2 / 3), "recall": 0.5}
    # F1 at 0.8: 2 * 1 * 0.5 / 1.5 = 0.667; at 0.5: 0.75; at 0.3 (both ties kept): 2 * 4/6 * 1 / (4/6 + 1) = 0.8
    assert o["best_f1"] == {"score": 0.3, "precision": pytest.approx(4 / 6), "recall": 1.0, "f1": pytest.approx(0.8)}
    assert o["precision_0.9"] == {"score": 0.8, "recall": 0.5}
    assert o["recall_0.95"] == {"score": 0.3, "precision": pytest.approx(4 / 6)}
    none = operating_points(rec, prec, scores, deployed=0.95)
    assert none["at_deployment"] == {"score": 0.95, "precision": None, "recall": 0.0}
    assert operating_points(np.zeros(0), np.zeros(0), np.zeros(0), 0.25)["best_f1"] is None


def test_voc_ap_of_a_known_curve():
    # 2 GT; detections TP, FP, TP -> precision 1, 0.5, 0.667 at recall 0.5, 0.5, 1 -> AP = 0.5*1 + 0.5*0.667
    rec = np.array([0.5, 0.5, 1.0])
    prec = np.array([1.0, 0.5, 2 / 3])
    assert voc_ap(rec, prec) == pytest.approx(0.5 + 0.5 * 2 / 3)


boxes = st.tuples(st.floats(0, 80), st.floats(0, 80), st.floats(1, 40), st.floats(1, 40)).map(
    lambda t: [t[0], t[1], t[0] + t[2], t[1] + t[3]])


@settings(max_examples=40, deadline=None)
@given(st.lists(boxes, min_size=1, max_size=6), st.lists(boxes, min_size=1, max_size=6))
def test_box_iou_properties(a, b):
    a, b = np.array(a), np.array(b)
    iou = box_iou(a, b)
    assert iou.shape == (len(a), len(b))
    assert (iou >= -1e-12).all() and (iou <= 1 + 1e-9).all()
    assert np.allclose(iou, box_iou(b, a).T)
    assert np.allclose(np.diag(box_iou(a, a)), 1.0)


# ------------------------------------------------------------------------------------------ commands


def _one_image(boxes, labels, scores, gt_boxes, gt_labels, difficult=None):
    gt = {"image_id": "a", "width": 200, "height": 100, "boxes": np.array(gt_boxes, float),
          "labels": np.array(gt_labels)}
    if difficult is not None:
        gt["difficult"] = np.array(difficult, bool)
    pred = {"image_id": "a", "boxes": np.array(boxes, float).reshape(-1, 4), "labels": np.array(labels),
            "scores": np.array(scores, float)}
    return [gt], [pred]


def test_ranking_bound_separates_bad_ranking_from_missing_boxes():
    gts = gt_case()
    preds = as_predictions(gts, score=0.5)
    # false boxes ranked above the true ones: AP50 drops, the oracle re-ranking puts them back below
    for p, (box, lab) in zip(preds, (([170, 80, 199, 99], 2), ([150, 75, 170, 95], 1))):
        p["boxes"] = np.vstack([p["boxes"], [box]])
        p["scores"] = np.append(p["scores"], 0.99)
        p["labels"] = np.append(p["labels"], lab)
    m = compute_metrics(gts, preds, with_ranking_bound=True)
    rb = m["ranking_bound"]
    assert m["AP50"] < 0.9 and rb["AP50"] == pytest.approx(1.0)
    assert rb["recall_ceiling"] == {"rice": 1.0, "weed": 1.0}
    assert "ranking_bound" not in compute_metrics(gts, preds)  # only on request
    # a weed drawn only as rice: missing for its class, found for either class; the bound is capped there
    missing = as_predictions(gts)
    missing[1]["labels"] = np.array([1, 1, 1])  # image b's small weed boxed as rice
    rb = ranking_bound(gts, missing)
    assert rb["recall_ceiling"]["weed"] == 0.5 and rb["recall_ceiling_any_class"]["weed"] == 1.0
    assert rb["per_class"]["weed"]["AP50"] == pytest.approx(0.5, abs=0.02)
    # scores outside [0, 1] are lifted past too
    gt, pred = _one_image([[0, 0, 10, 10], [50, 50, 80, 80]], [2, 2], [5.0, 0.3], [[50, 50, 80, 80]], [2])
    assert compute_metrics(gt, pred)["per_class"]["weed"]["AP50"] < 0.9
    assert ranking_bound(gt, pred)["per_class"]["weed"]["AP50"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="iou_thr 0.3"):
        ranking_bound(gt, pred, iou_thr=0.3)


def test_ranking_bound_ranks_duplicates_below_and_counts_each_box_once():
    a, b = [10, 10, 50, 50], [100, 10, 140, 50]
    # a duplicate on A outranks the hit on B: the oracle drops the duplicate below B's hit
    gt, pred = _one_image([a, [11, 10, 51, 50], b], [1, 1, 1], [0.9, 0.8, 0.7], [a, b], [1, 1])
    plain = compute_metrics(gt, pred)["per_class"]["rice"]["AP50"]
    rb = ranking_bound(gt, pred)
    assert plain < 0.9 and rb["per_class"]["rice"]["AP50"] == pytest.approx(1.0)
    # three detections on A and none on B: half the boxes drawn, however many detections
    gt, pred = _one_image([a, [11, 10, 51, 50], [10, 11, 50, 51]], [1, 1, 1], [0.9, 0.8, 0.7], [a, b], [1, 1])
    assert ranking_bound(gt, pred)["recall_ceiling"]["rice"] == 0.5
    # a box of the other class on a weed does not make it drawn for its own class
    gt, pred = _one_image([a], [1], [0.9], [a], [2])
    rb = ranking_bound(gt, pred)
    assert rb["recall_ceiling"]["weed"] == 0.0 and rb["recall_ceiling_any_class"]["weed"] == 1.0
    assert rb["per_class"]["weed"]["AP50"] == pytest.approx(0.0)


def test_ranking_bound_leaves_difficult_boxes_and_the_per_image_cap_as_plain_ap_does():
    a, b = [10, 10, 50, 50], [100, 10, 140, 50]
    # a hit on a difficult weed and a missed ordinary one: nothing of the ordinary boxes is drawn
    gt, pred = _one_image([a], [2], [0.9], [a, b], [2, 2], difficult=[True, False])
    rb = ranking_bound(gt, pred)
    assert rb["recall_ceiling"]["weed"] == 0.0 and rb["per_class"]["weed"]["AP50"] == pytest.approx(0.0)
    # the difficult box is not counted: one ordinary weed, drawn once
    gt, pred = _one_image([a, b], [2, 2], [0.9, 0.2], [a, b], [2, 2], difficult=[True, False])
    assert ranking_bound(gt, pred)["recall_ceiling"]["weed"] == 1.0
    # the per-image cap: detections past the max_detections best are not pulled in by the oracle
    fps = [[150 + i, 60, 160 + i, 70] for i in range(12)]
    gt, pred = _one_image(fps + [a, b], [1] * 14, [0.9] * 12 + [0.2, 0.1], [a, b], [1, 1])
    assert compute_metrics(gt, pred, max_detections=10)["per_class"]["rice"]["AP50"] == pytest.approx(0.0)
    rb = ranking_bound(gt, pred, max_detections=10)
    assert rb["recall_ceiling"]["rice"] == 0.0 and rb["per_class"]["rice"]["AP50"] == pytest.approx(0.0)
    assert ranking_bound(gt, pred, max_detections=20)["per_class"]["rice"]["AP50"] == pytest.approx(1.0)


def test_max_detections_below_ten_is_the_cap_coco_uses():
    boxes = [[10 + 20 * i, 10, 25 + 20 * i, 25] for i in range(8)]
    gt, pred = _one_image(boxes, [1] * 8, [0.9 - 0.01 * i for i in range(8)], boxes, [1] * 8)
    assert compute_metrics(gt, pred, max_detections=100)["per_class"]["rice"]["AP50"] == pytest.approx(1.0)
    # 5 of the 8 plants can be counted: recall stops at 0.625 (COCOeval used to be asked for 10 here)
    five = compute_metrics(gt, pred, max_detections=5)["per_class"]["rice"]["AP50"]
    assert five == pytest.approx(63 / 101, abs=1e-6)  # the recall points 0, 0.01, ..., 0.62


def test_predictions_of_one_image_in_two_entries_count_as_one_entry():
    """COCO's results format gives each detection its own entry: entries that share an image_id are one
    image's detections, in every metric (the VOC AP used to keep only the last entry, the relaxed figures
    matched each entry on its own, so two halves could both take the same box)."""
    gts = gt_case()
    whole = as_predictions(gts, shift_frac=0.05)
    for p, s in zip(whole, (0.9, 0.7)):
        p["scores"] = np.linspace(s, s - 0.2, len(p["scores"]))
    halves = []
    for p in whole:
        for part in (slice(0, 1), slice(1, None)):
            halves.append({"image_id": p["image_id"], "boxes": p["boxes"][part], "scores": p["scores"][part],
                           "labels": p["labels"][part]})
    twice = whole + [dict(p) for p in whole]  # every detection given twice: duplicates, not new plants
    a = compute_metrics(gts, whole, with_ranking_bound=True)
    b = compute_metrics(gts, halves, with_ranking_bound=True)
    assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
    c = compute_metrics(gts, twice)
    # the copies are false positives in the VOC AP as in COCO's (the VOC AP used to see one copy only)
    assert c["per_class"]["rice"]["AP50_voc"] < a["per_class"]["rice"]["AP50_voc"] == pytest.approx(1.0)
    assert c["per_class"]["rice"]["AP50"] < a["per_class"]["rice"]["AP50"]
    assert c["relaxed"]["precision50"] == pytest.approx(0.5)  # each box taken once, by one of its two copies
    with pytest.raises(ValueError, match="image_id 'a' is given twice"):
        compute_metrics(gts + [gts[0]], whole)


def test_eval_command_writes_nested_metrics_and_pr_curves(tiny_model, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:3:96", "--out", str(out), "-q"])
    assert rc == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    for k in ("AP", "AP50", "AP75", "AP25"):
        assert k in m and (m[k] is None or 0.0 <= m[k] <= 1.0)
    assert set(m["per_class"]) == {"rice", "weed"} and "AP50" in m["per_class"]["weed"]
    assert "fraction_pred_iou25" in m["relaxed"]
    rb = m["ranking_bound"]
    assert set(rb["recall_ceiling"]) == {"rice", "weed"}
    assert rb["AP50"] is None or rb["AP50"] >= m["AP50"] - 1e-9  # re-ranking the same boxes never loses
    assert (out / "pr_curves.png").stat().st_size > 1000
    assert len(json.loads((out / "predictions.json").read_text())) == 3
    assert set(m["errors"]) <= {"rice", "weed", "difficult (any class)"}
    assert (out / "errors.png").stat().st_size > 1000
    import csv

    rows = list(csv.DictReader((out / "per_image.csv").open()))
    assert len(rows) == 3 and sum(int(r["boxes"]) for r in rows) == (
        m["per_class"]["rice"]["num_gt"] + m["per_class"]["weed"]["num_gt"])
    printed = capsys.readouterr().out
    assert "AP50" in printed and "ranking_bound: an oracle re-ranking" in printed
    assert "errors (what became of each box, spec detections at score >= rice 0.25, weed 0.15, IoU 0.5" in printed
    assert "operating points (IoU 0.5" in printed and "best_f1" in m["per_class"]["rice"]["operating_points"]
    assert any(line.startswith("  rice (") and "only as the other class" in line for line in printed.splitlines())
    assert set(m["detections"]) == {"rice", "weed"}  # both classes, detections or not (same keys for any model)
    assert ("detections (what each detection" in printed) == any(v["detections"] for v in m["detections"].values())
    n_hard = m["per_class"]["rice"]["num_difficult"] + m["per_class"]["weed"]["num_difficult"]
    assert n_hard > 0 and m["protocol"] == "difficult boxes ignored"
    # --every-box: the difficult boxes become ordinary ground truth
    rc = cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:3:96", "--out", str(out), "-q",
                   "--every-box"])
    assert rc == 0
    e = json.loads((out / "metrics.json").read_text())
    assert e["protocol"] == "every box counts"
    assert e["per_class"]["rice"]["num_difficult"] == 0 and e["per_class"]["weed"]["num_difficult"] == 0
    assert (e["per_class"]["rice"]["num_gt"] + e["per_class"]["weed"]["num_gt"]
            == m["per_class"]["rice"]["num_gt"] + m["per_class"]["weed"]["num_gt"] + n_hard)


def test_outcomes_come_from_the_deployment_call_not_the_evaluations_detections():
    """``path_predictions`` calls the detector as the named deployment call does (the detection node's
    floors, cap and candidate limit for "spray"); ``path_outcomes`` reads them at that call's floors and
    counts the frames that call would refuse."""
    import torch

    from agrinav.perception.evaluate import DETECTION_PATHS, path_outcomes, path_predictions
    from agrinav.perception.thresholds import SPRAY_MAX_CANDIDATES, SPRAY_MAX_DETECTIONS, SPRAY_SCORE_THRESHOLDS
    from agrinav.perception.data import open_dataset

    calls = []

    class Fake:
        input_size = 64

        def batch_predictor(self, score_threshold=None, max_detections=100, candidate_limit=None):
            calls.append((score_threshold, max_detections, candidate_limit))

            def run(images):
                return [{"boxes": torch.tensor([[0.0, 0.0, 32.0, 32.0]]), "scores": torch.tensor([0.1]),
                         "labels": torch.tensor([1]), "num_candidates": 7} for _ in images]
            return run

    ds = open_dataset("synthetic:5:2:64")
    preds = path_predictions(Fake(), [ds], "spray")
    assert calls == [(SPRAY_SCORE_THRESHOLDS, SPRAY_MAX_DETECTIONS, SPRAY_MAX_CANDIDATES)]
    assert len(preds) == 2 and preds[0]["num_candidates"] == 7
    assert DETECTION_PATHS["spec"][:2] == ({1: 0.25, 2: 0.15}, 100)
    # a rice plant boxed at 0.1: seen by the spraying path (rice from 0.05), missed at tau_rice 0.25
    gts = [{"image_id": "a", "width": 64, "height": 64, "boxes": np.array([[0, 0, 32, 32]], float),
            "labels": np.array([1])}]
    one = [{"image_id": "a", "boxes": np.array([[0, 0, 32, 32]], float), "scores": np.array([0.1]),
            "labels": np.array([1])}]
    assert path_outcomes(gts, one, "spray")["errors"]["rice"]["right_class"] == 1.0
    assert path_outcomes(gts, one, "spec")["errors"]["rice"]["missed"] == 1.0
    assert path_outcomes(gts, one, "spray")["detections"]["rice"]["true"] == 1.0
    assert {k: v["detections"] for k, v in path_outcomes(gts, one, "spec")["detections"].items()} == {"rice": 0, "weed": 0}
    assert path_outcomes(gts, one, "spec")["detections"]["rice"]["true"] is None  # no detection: no share
    # refused frames: an output that reached the cap, or more candidates than the limit
    full = [{**one[0], "boxes": np.tile(one[0]["boxes"], (100, 1)), "scores": np.full(100, 0.9),
             "labels": np.ones(100, int), "num_candidates": 100}]
    assert path_outcomes(gts, full, "spec")["frames_at_limit"] == 1
    assert path_outcomes(gts, full, "spray")["frames_at_limit"] == 0
    for n in (SPRAY_MAX_CANDIDATES + 1, None):  # more candidates than the limit, or no count: the node refuses
        p = {**one[0], "num_candidates": n} if n else one[0]
        assert path_outcomes(gts, [p], "spray")["frames_at_limit"] == 1


def test_eval_outcomes_option_names_the_call_it_describes(tiny_model, tmp_path, capsys):
    out = tmp_path / "e"
    assert cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:3:96", "--out", str(out), "-q",
                     "--outcomes", "spray"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["outcomes"] == "spray" and m["frames_at_limit"] == 0 and m["outcomes_input_size"] == 96
    assert all(v["min_score"] == {"rice": 0.05, "weed": 0.15} for v in m["errors"].values())
    assert "spray detections at score >= rice 0.05, weed 0.15" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:3:96", "--out", str(out), "-q",
                  "--outcomes", "loose"])
    assert e.value.code == 2 and "invalid choice: 'loose'" in capsys.readouterr().err


def test_one_forward_pass_gives_each_call_what_its_own_pass_gives(confident_model):
    """``multi_predictor`` runs the network once and post-processes per call: the evaluation's and the
    spraying call's detections equal those of two separate passes; ``path_predictions(also=...)`` uses it."""
    from agrinav.perception.data import open_dataset
    from agrinav.perception.detect import load_detector
    from agrinav.perception.evaluate import DETECTION_PATHS, path_predictions, predict_datasets

    det = load_detector(str(confident_model))
    ds = open_dataset("synthetic:5:3:96")
    floors, cap, cand = DETECTION_PATHS["spray"]
    ev = {"score_threshold": 0.01, "max_detections": 100}
    a, b = path_predictions(det, [ds], "spray", also=ev, also_size=96)
    sep_a = predict_datasets(det.batch_predictor(**ev), [ds], 96)
    sep_b = predict_datasets(det.batch_predictor(floors, cap, candidate_limit=cand), [ds], 96)
    for one, two in ((a, sep_a), (b, sep_b)):
        assert len(one) == len(two) == 3
        for x, y in zip(one, two):
            assert np.array_equal(x["boxes"], y["boxes"]) and np.array_equal(x["scores"], y["scores"])
            assert np.array_equal(x["labels"], y["labels"])
    assert sum(len(p["scores"]) for p in b) > 0 and b[0]["num_candidates"] >= len(b[0]["scores"])
    # at another evaluation size: two passes, the path at the model's own size
    c, d = path_predictions(det, [ds], "spray", also=ev, also_size=128)
    assert all(np.array_equal(x["boxes"], y["boxes"]) for x, y in zip(d, sep_b))
    # the network runs once per batch for both calls
    runs = []
    raw = det.raw_outputs
    det.raw_outputs = lambda images: runs.append(len(images)) or raw(images)
    path_predictions(det, [ds], "spray", also=ev, also_size=96, batch_size=2)
    assert runs == [2, 1]
    # no image at all: two empty lists, not one
    from agrinav.perception.data import DetectionDataset

    assert path_predictions(det, [DetectionDataset([])], "spray", also=ev, also_size=96) == ([], [])


def test_eval_outcomes_with_detections_fill_every_output(confident_model, tmp_path, capsys):
    """With boxes above the floors: the detections block is printed, errors.png gets its second panel,
    per_image.csv counts each image's detections, and the per-image totals add up to the figures."""
    import csv

    from PIL import Image

    out = tmp_path / "e"
    assert cli.main(["eval", "--model", str(confident_model), "--dataset", "synthetic:5:3:96", "--out", str(out),
                     "-q", "--outcomes", "spray"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    printed = capsys.readouterr().out
    assert m["detections"] and "detections (what each detection" in printed
    rows = list(csv.DictReader((out / "per_image.csv").open()))
    dets = sum(v["detections"] for v in m["detections"].values())
    assert sum(int(r["detections"]) for r in rows) == dets > 0
    assert sum(int(r["found"]) for r in rows) == round(sum(v["right_class"] * v["boxes"] for k, v in m["errors"].items()
                                                         if k != "difficult (any class)"))
    assert Image.open(out / "errors.png").size[1] > 400  # two panels


def test_eval_writes_coco_files_that_pycocotools_scores_as_we_do(tiny_model, tmp_path):
    """coco/ground_truth.json and coco/detections.json: pycocotools run by hand on them gives the AP and
    AP50 of metrics.json, difficult boxes as crowd regions included, so anyone can check our figures."""
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    out = tmp_path / "e"
    assert cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:6:96", "--out", str(out), "-q",
                     "--score-threshold", "0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["per_class"]["rice"]["num_difficult"] + m["per_class"]["weed"]["num_difficult"] > 0
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(out / "coco" / "ground_truth.json"))
        ev = COCOeval(gt, gt.loadRes(str(out / "coco" / "detections.json")), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert not (out / "coco" / "images").exists()  # annotations only
    assert ev.stats[0] == pytest.approx(m["AP"], abs=1e-9) and ev.stats[1] == pytest.approx(m["AP50"], abs=1e-9)
    assert m["AP50"] > 0


def test_eval_nms_iou_changes_what_nms_keeps(tmp_path):
    """--nms-iou reaches NMS: a looser overlap keeps more of the overlapping boxes, and metrics.json
    records the value used (the model's 0.45 without the option)."""
    counts = {}
    for iou in (None, "0.2", "0.9"):
        out = tmp_path / f"e{iou}"
        argv = ["eval", "--model", "bundled", "--dataset", "synthetic:5:2", "--out", str(out), "-q",
                "--max-detections", "2000"]  # not capped at 100 per image
        assert cli.main(argv + ([] if iou is None else ["--nms-iou", iou])) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert m["nms_iou"] == (0.45 if iou is None else float(iou))
        counts[iou] = sum(len(p["scores"]) for p in json.loads((out / "predictions.json").read_text()))
    assert counts["0.2"] < counts[None] < counts["0.9"]
    with pytest.raises(SystemExit):
        cli.main(["eval", "--model", "bundled", "--dataset", "synthetic:5:2", "--out", str(tmp_path / "x"),
                  "--nms-iou", "0"])


def test_eval_pre_nms_top_k_cuts_candidates(tiny_model, tmp_path):
    out = tmp_path / "eval"
    assert cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:2:96", "--out", str(out), "-q",
                     "--pre-nms-top-k", "5"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["pre_nms_top_k"] == 5
    assert all(len(p["scores"]) <= 5 for p in json.loads((out / "predictions.json").read_text()))
    with pytest.raises(SystemExit):
        cli.main(["eval", "--model", str(tiny_model), "--dataset", "synthetic:5:2:96", "--out", str(out),
                  "--pre-nms-top-k", "0"])


def test_eval_bad_model_and_dataset_are_one_line_errors(tiny_model, tmp_path, capsys):
    rc = cli.main(["eval", "--model", str(tmp_path / "nope.pt"), "--dataset", "synthetic:5:2:96",
                   "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope.pt" in err[0]
    rc = cli.main(["eval", "--model", str(tiny_model), "--dataset", "voc:" + str(tmp_path / "missing"),
                   "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing" in err[0]
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    rc = cli.main(["eval", "--model", str(junk), "--dataset", "synthetic:5:2:96", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "junk.pt" in err[0]


def frames_as_png(spec: str, folder: Path) -> list[str]:
    """The images of a (synthetic) dataset spec saved as ``img<i>.png`` in ``folder``: their paths."""
    from PIL import Image

    from agrinav.perception.data import open_dataset

    ds = open_dataset(spec)
    paths = []
    for i in range(len(ds)):
        p = folder / f"img{i}.png"
        Image.fromarray(ds.load_image(i)).save(p)
        paths.append(str(p))
    return paths


def test_detect_command_writes_json_and_annotated_images(tiny_model, tmp_path, capsys):
    from PIL import Image

    paths = frames_as_png("synthetic:7:2:96", tmp_path)
    out = tmp_path / "det"
    rc = cli.main(["detect", *paths, "--model", str(tiny_model), "--out", str(out), "--score-threshold", "0.0"])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "img0.json").read_text())
    assert set(doc) >= {"labels", "names", "scores", "xyxy"}
    assert len(doc["labels"]) == len(doc["names"]) == len(doc["scores"]) == len(doc["xyxy"]) > 0
    assert all(n in ("rice", "weed") for n in doc["names"])
    assert all(0 <= v <= 96 for b in doc["xyxy"] for v in b)
    assert Image.open(out / "img1_det.png").size == (96, 96)
    assert len(json.loads((out / "detections.json").read_text())) == 2
    assert not (out / "voc").exists()
    # --voc: the same detections as a Pascal VOC folder that the VOC reader reads back
    rc = cli.main(["detect", *paths, "--model", str(tiny_model), "--out", str(out), "--score-threshold", "0.0",
                   "--voc"])
    assert rc == 0 and "as Pascal VOC" in capsys.readouterr().out
    from agrinav.perception.data import ReadParams, open_dataset

    back = {s.image_id: s for s in open_dataset(f"voc:{out / 'voc'}", params=ReadParams(keep_empty=True))}
    for stem in ("img0", "img1"):
        d = json.loads((out / f"{stem}.json").read_text())
        b = back[stem]
        keep = [i for i, x in enumerate(d["xyxy"]) if x[2] - x[0] > 1 and x[3] - x[1] > 1]  # VOC drops <= 1 px
        assert keep
        assert b.labels.tolist() == [d["labels"][i] for i in keep]
        assert np.allclose(b.boxes, [d["xyxy"][i] for i in keep], atol=0.011)
        assert b.meta["box_scores"] == [d["scores"][i] for i in keep]
        assert (out / "voc" / "images" / f"{stem}.png").is_file()
    # a second run into the same folder would mix its pre-labels with these: refused; so is a file there
    assert cli.main(["detect", paths[0], "--model", str(tiny_model), "--out", str(out), "--voc"]) == 2
    assert "already holds a VOC folder" in capsys.readouterr().err
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "voc").write_text("x")
    assert cli.main(["detect", paths[0], "--model", str(tiny_model), "--out", str(tmp_path / "f"), "--voc"]) == 2
    err = capsys.readouterr().err
    assert "is a file, where the VOC folder goes" in err and "Traceback" not in err


def test_pre_label_scores_stay_with_their_boxes_when_the_voc_reader_drops_one(tmp_path):
    """``box_scores`` is a per-box list: when the reader drops a box of 1 px or less, it drops that box's
    entry with it, so no score lands on another box."""
    from agrinav.perception.data import DetectionDataset, ReadParams, Sample, open_dataset, write_voc

    img = np.zeros((40, 40, 3), np.uint8)
    s = Sample(image_id="f", path=None, image=img, width=40, height=40,
               boxes=np.array([[1, 1, 10, 10], [12, 12, 12.5, 20], [20, 20, 30, 30]], float),
               labels=np.array([1, 2, 2]), meta={"box_scores": [0.9, 0.8, 0.7]})
    write_voc(DetectionDataset([s]), tmp_path / "v")
    back = open_dataset(f"voc:{tmp_path / 'v'}", params=ReadParams(keep_empty=True)).samples[0]
    assert back.labels.tolist() == [1, 2] and back.meta["box_scores"] == [0.9, 0.7]


def _voc_with_an_empty_image(root):
    from PIL import Image

    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    rng = np.random.default_rng(0)
    objs = {"plants": "<object><name>rice</name><bndbox><xmin>5</xmin><ymin>5</ymin><xmax>40</xmax>"
                      "<ymax>40</ymax></bndbox></object>",
            "bare": "",  # a frame without a plant: what a detector finds there is a false positive
            "tiny": "<object><name>weed</name><bndbox><xmin>5</xmin><ymin>5</ymin><xmax>5.5</xmax>"
                    "<ymax>30</ymax></bndbox></object>"}  # only a degenerate box: dropped, image kept empty
    for stem, obj in objs.items():
        Image.fromarray(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)).save(root / "images" / f"{stem}.png")
        (root / "annotations" / f"{stem}.xml").write_text(
            f"<annotation><filename>{stem}.png</filename><size><width>96</width><height>96</height>"
            f"<depth>3</depth></size>{obj}</annotation>")
    return root


def test_eval_keeps_images_without_a_box_and_reports_what_was_dropped(tiny_model, tmp_path, capsys):
    data = _voc_with_an_empty_image(tmp_path / "voc")
    out = tmp_path / "eval"
    rc = cli.main(["eval", "--model", str(tiny_model), "--dataset", f"voc:{data}", "--out", str(out), "-q",
                   "--score-threshold", "0.0"])
    assert rc == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    preds = {p["image_id"].split(":", 1)[1]: p for p in json.loads((out / "predictions.json").read_text())}
    assert set(preds) == {"plants", "bare", "tiny"}  # training would drop the last two; evaluation must not
    assert m["num_images_without_box"] == 2
    assert m["dropped"] == {"degenerate_box": 1}
    rep = json.loads((out / "data_report.json").read_text())
    assert [(Path(e["file"]).name, e["reason"]) for e in rep["entries"]] == [("tiny.xml", "degenerate_box")]
    assert m["num_images"] == 3  # the empty frames reach the metrics too (how they count: the test below)


def test_a_detection_on_a_frame_without_plants_is_a_false_positive():
    gts = [{"image_id": "plant", "width": 100, "height": 100, "boxes": np.array([[10.0, 10, 60, 60]]),
            "labels": np.array([1])},
           {"image_id": "mud", "width": 100, "height": 100, "boxes": np.zeros((0, 4)), "labels": np.zeros(0, int)}]
    found = {"image_id": "plant", "boxes": np.array([[10.0, 10, 60, 60]]), "scores": np.array([0.5]),
             "labels": np.array([1])}
    ghost = {"image_id": "mud", "boxes": np.array([[20.0, 20, 70, 70]]), "scores": np.array([0.9]),
             "labels": np.array([1])}
    alone = compute_metrics(gts, [found])
    both = compute_metrics(gts, [found, ghost])
    assert alone["per_class"]["rice"]["AP50"] == pytest.approx(1.0)
    # the ghost outranks the real plant: precision 0.5 at full recall
    assert both["per_class"]["rice"]["AP50"] == pytest.approx(0.5, abs=0.01)
    assert both["per_class"]["rice"]["AP50_voc"] == pytest.approx(0.5)
    assert both["relaxed"]["num_pred"] == 2 and both["relaxed"]["precision50"] == pytest.approx(0.5)
    assert both["relaxed"]["recall50"] == pytest.approx(1.0)


def test_detect_keeps_outputs_of_images_with_the_same_name_apart(tiny_model, tmp_path, capsys):
    from PIL import Image

    paths = []
    # x.png twice, a real x_2.png, and an image called like the combined file
    for folder, name, size in (("a", "x", 64), ("b", "x", 80), ("c", "x_2", 72), ("d", "detections", 56)):
        (tmp_path / folder).mkdir()
        p = tmp_path / folder / f"{name}.png"
        Image.fromarray(np.full((size, size, 3), 90, np.uint8)).save(p)
        paths.append(str(p))
    out = tmp_path / "det"
    assert cli.main(["detect", *paths, "--model", str(tiny_model), "--out", str(out)]) == 0, capsys.readouterr().err
    docs = json.loads((out / "detections.json").read_text())
    stems = [d["outputs"][0][:-len(".json")] for d in docs]
    assert stems == ["x", "x_2", "x_2_2", "detections_2"]
    assert all(d["outputs"] == [f"{s}.json", f"{s}_det.png"] for d, s in zip(docs, stems))
    for path, stem, size in zip(paths, stems, (64, 80, 72, 56)):  # each image's files are its own
        assert json.loads((out / f"{stem}.json").read_text())["image"] == path
        assert Image.open(out / f"{stem}_det.png").size == (size, size)
    assert len(docs) == 4


def test_eval_names_a_truncated_image_once_with_the_dataset(tiny_model, tmp_path, capsys):
    data = _voc_with_an_empty_image(tmp_path / "voc")
    png = data / "images" / "plants.png"
    png.write_bytes(png.read_bytes()[:200])  # the header survives, the pixels do not
    rc = cli.main(["eval", "--model", str(tiny_model), "--dataset", f"voc:{data}", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].count("plants.png") == 1 and f"eval dataset 'voc:{data}'" in err[0]


def test_detect_corrupt_image_is_a_one_line_error(tiny_model, tmp_path, capsys):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff not really a jpeg")
    rc = cli.main(["detect", str(bad), "--model", str(tiny_model), "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bad.jpg" in err[0]
    assert not (tmp_path / "d" / "bad.json").exists()


def test_bundled_model_loads_and_detects():
    from agrinav.perception.detect import load_detector
    from agrinav.perception.models import BUNDLED_PATH

    if not BUNDLED_PATH.is_file():
        pytest.skip(f"no bundled weights at {BUNDLED_PATH}")
    det = load_detector("bundled")
    assert det.input_size == 512 and det.meta["recipe"] == "bundled"
    assert sum(p.numel() for p in det.model.parameters()) < 2_000_000
    d = det.predict(np.full((300, 400, 3), 90, np.uint8))
    assert d["boxes"].shape[1] == 4 and set(d["labels"].tolist()) <= {1, 2}


def test_the_accurate_bundled_model_is_the_grown_head_with_per_level_norms():
    from agrinav.perception.detect import DetectError, load_detector
    from agrinav.perception.models import BUNDLED_MODELS, bundled_file

    path = bundled_file("bundled-accurate")
    if not path.is_file():
        pytest.skip(f"no bundled weights at {path}")
    det = load_detector("bundled-accurate")
    fast = load_detector("bundled")
    cfg = det.model.config
    assert cfg["head_residual_blocks"] == 1 and cfg["head_level_norms"] and det.input_size == fast.input_size
    n, n_fast = (sum(p.numel() for p in d.model.parameters()) for d in (det, fast))
    assert n_fast < n < 1_000_000
    d = det.predict(np.full((300, 400, 3), 90, np.uint8))
    assert d["boxes"].shape[1] == 4 and set(d["labels"].tolist()) <= {1, 2}
    with pytest.raises(DetectError, match="bundled-accurat: no such model file .*" + ", ".join(BUNDLED_MODELS)):
        load_detector("bundled-accurat")


def test_errors_by_form_counts_right_class_other_class_and_misses():
    from types import SimpleNamespace

    from agrinav.perception.bench import errors_by_form

    s = SimpleNamespace(boxes=np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50], [60, 60, 70, 70]], float),
                        labels=np.array([1, 2, 2, 2]), meta={"box_kinds": ["rice", "grass", "grass", "sedge"]})
    pred = {"boxes": np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50], [60, 60, 70, 70],
                               [0, 0, 10, 16]], float),  # the last: a loose rice box (IoU 0.63 -> no effect)
            "scores": np.array([0.9, 0.8, 0.2, 0.9, 0.5]), "labels": np.array([1, 1, 2, 2, 1])}
    r = errors_by_form(SimpleNamespace(samples=[s]), [pred], min_score=0.3)
    assert r["rice"]["right_class"] == 1.0
    # grass: one called rice (other class only), one found only below the score floor (missed)
    assert r["grass"]["boxes"] == 2 and r["grass"]["right_class"] == 0.0
    assert r["grass"]["other_class_only"] == 0.5 and r["grass"]["missed"] == 0.5
    assert r["sedge"] == {"boxes": 1, "right_class": 1.0, "other_class_only": 0.0, "loose_only": 0.0, "missed": 0.0,
                          "difficult": 0.0, "min_score": 0.3}
    for v in r.values():
        assert v["right_class"] + v["other_class_only"] + v["loose_only"] + v["missed"] == pytest.approx(1.0)
    # a weed found only by a box at IoU 0.4 counts as loose, not as found or missed
    s2 = SimpleNamespace(boxes=np.array([[0, 0, 10, 10]], float), labels=np.array([2]), meta={"box_kinds": ["grass"]})
    p2 = {"boxes": np.array([[0, 0, 10, 25]], float), "scores": np.array([0.9]), "labels": np.array([2])}
    r2 = errors_by_form(SimpleNamespace(samples=[s2]), [p2], min_score=0.3)
    assert r2["grass"]["loose_only"] == 1.0 and r2["grass"]["missed"] == 0.0
    # difficult boxes get a row of their own, whatever their form
    s.difficult = np.array([False, False, True, False])
    r3 = errors_by_form(SimpleNamespace(samples=[s]), [pred], min_score=0.3)
    assert r3["grass"]["boxes"] == 1 and r3["grass"]["other_class_only"] == 1.0
    assert r3["difficult (any form)"]["boxes"] == 1 and r3["difficult (any form)"]["missed"] == 1.0


def test_error_shares_uses_each_class_threshold_and_groups_difficult_boxes_by_default():
    """The eval's ``errors``: per class at the deployment thresholds (rice 0.25, weed 0.15). A rice plant
    seen only as weed is the one a rice veto would miss."""
    from agrinav.perception.evaluate import DIFFICULT_ROW, error_shares

    gts = [{"image_id": "a", "width": 100, "height": 100,
            "boxes": np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50], [60, 60, 70, 70]], float),
            "labels": np.array([1, 1, 2, 2]), "difficult": np.array([False, False, False, True])}]
    preds = [{"image_id": "a", "boxes": np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]], float),
              "scores": np.array([0.2, 0.9, 0.2]), "labels": np.array([1, 2, 2])}]
    e = error_shares(gts, preds)
    # rice 1: its box scores 0.2, under tau_rice 0.25 -> missed; rice 2: only a weed box -> other class only
    assert e["rice"]["boxes"] == 2 and e["rice"]["missed"] == 0.5 and e["rice"]["other_class_only"] == 0.5
    assert e["weed"] == {"boxes": 1, "right_class": 1.0, "other_class_only": 0.0, "loose_only": 0.0, "missed": 0.0,
                         "difficult": 0.0, "min_score": {"rice": 0.25, "weed": 0.15}}  # 0.2 >= tau_weed 0.15
    assert e[DIFFICULT_ROW]["boxes"] == 1 and e[DIFFICULT_ROW]["difficult"] == 1.0
    assert "errors" not in compute_metrics(gts, preds)  # they describe a deployment call's own detections
    one = error_shares(gts, preds, min_score=0.1)
    assert one["rice"]["right_class"] == 0.5 and one["rice"]["min_score"] == 0.1


def test_detection_shares_name_what_each_false_detection_is():
    from agrinav.perception.evaluate import detection_shares

    gts = [{"image_id": "a", "width": 200, "height": 100,
            "boxes": np.array([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10], [60, 0, 70, 10]], float),
            "labels": np.array([2, 1, 2, 2]), "difficult": np.array([False, False, False, True])}]
    weed = np.array([[0, 0, 10, 10],     # takes weed 1: true
                     [0, 0, 10, 11],     # the same plant again: duplicate
                     [20, 0, 30, 10],    # on the rice plant: other class
                     [40, 0, 50, 25],    # weed 3 at IoU 0.4: loose
                     [60, 0, 70, 10],    # on the difficult weed: ignored by AP
                     [150, 50, 160, 60],  # nothing there: background
                     [20, 0, 30, 26]], float)  # the rice plant at IoU 0.38: loose on the other class
    preds = [{"image_id": "a", "boxes": weed, "scores": np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3]),
              "labels": np.full(7, 2)}]
    d = detection_shares(gts, preds)
    assert set(d) == {"rice", "weed"} and d["rice"]["detections"] == 0 and d["weed"]["detections"] == 7
    for k in ("true", "duplicate", "other_class", "loose", "on_difficult", "background", "loose_other_class"):
        assert d["weed"][k] == pytest.approx(1 / 7), k
    # below tau_weed 0.15 a detection is not counted; rice at tau_rice 0.25
    preds[0]["scores"][-1] = 0.1
    assert detection_shares(gts, preds)["weed"]["detections"] == 6
    from agrinav.perception.evaluate import path_outcomes

    assert path_outcomes(gts, preds)["detections"] == detection_shares(gts, preds)


def test_per_image_rows_count_what_became_of_each_frames_plants():
    from agrinav.perception.evaluate import per_image_rows

    gts = [{"image_id": "a", "width": 100, "height": 100,
            "boxes": np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]], float),
            "labels": np.array([1, 1, 2])},
           {"image_id": "b", "width": 100, "height": 100, "boxes": np.zeros((0, 4)), "labels": np.zeros(0, int)}]
    preds = [{"image_id": "a", "boxes": np.array([[0, 0, 10, 10], [20, 20, 30, 30], [70, 70, 90, 90]], float),
              "scores": np.array([0.9, 0.8, 0.7]), "labels": np.array([1, 2, 2])},
             {"image_id": "b", "boxes": np.array([[5, 5, 9, 9]], float), "scores": np.array([0.6]),
              "labels": np.array([2])}]
    a, b = per_image_rows(gts, preds, files=["x/a.png", "x/b.png"])
    assert a == {"image_id": "a", "file": "x/a.png", "boxes": 3, "found": 1, "other_class_only": 1, "loose_only": 0,
                 "missed": 1, "rice_only_as_weed": 1, "detections": 3, "false_detections": 2,
                 "uncertainty": pytest.approx(sum(-(s * np.log2(s) + (1 - s) * np.log2(1 - s)) for s in (0.9, 0.8, 0.7)),
                                              abs=1e-4)}
    assert (b["boxes"], b["detections"], b["false_detections"], b["rice_only_as_weed"]) == (0, 1, 1, 0)


def test_errors_by_side_bins_boxes_by_the_root_of_their_area():
    from types import SimpleNamespace

    from agrinav.perception.bench import errors_by_side

    # sides: 6 (6x6), 10 (5x20: root of area 100), 30 and 30 px; edges 8 and 16 -> bins [0, 8), [8, 16), >= 16
    s = SimpleNamespace(boxes=np.array([[0, 0, 6, 6], [20, 0, 25, 20], [40, 40, 70, 70], [100, 100, 130, 130]], float),
                        labels=np.array([2, 1, 1, 2]), difficult=np.array([True, False, False, False]), meta={})
    pred = {"boxes": np.array([[20, 0, 25, 20], [40, 40, 70, 70], [100, 100, 130, 130]], float),
            "scores": np.array([0.9, 0.9, 0.1]), "labels": np.array([2, 1, 2])}  # the 10 px rice called weed
    r = errors_by_side(SimpleNamespace(samples=[s]), [pred], min_score=0.3, edges=(8, 16))
    assert [b["side_px"] for b in r] == [[0.0, 8.0], [8.0, 16.0], [16.0, None]]
    assert [b["boxes"] for b in r] == [1, 1, 2]
    assert r[0]["missed"] == 1.0 and r[0]["difficult"] == 1.0
    assert r[1]["other_class_only"] == 1.0 and r[1]["difficult"] == 0.0
    assert r[2]["right_class"] == 0.5 and r[2]["missed"] == 0.5  # the second weed only below the score floor
    # a bin with no box is left out, not reported as an empty row
    r2 = errors_by_side(SimpleNamespace(samples=[s]), [pred], min_score=0.3, edges=(8, 9, 16))
    assert [b["side_px"] for b in r2] == [[0.0, 8.0], [9.0, 16.0], [16.0, None]]


def test_difficult_boxes_are_neither_missed_nor_matched():
    """VOC / COCO protocol: a difficult box nobody finds costs nothing, a detection on one is no false
    positive; the same boxes not marked difficult cost recall and precision."""
    gts = gt_case()
    gts[1]["difficult"] = np.array([False, True, False])  # image b's second rice box
    preds = as_predictions(gts)
    missed = [{k: (v[[0, 2]] if k in ("boxes", "scores", "labels") and p["image_id"] == "b" else v)
               for k, v in p.items()} for p in preds]  # the difficult box not found
    for p in (preds, missed):
        m = compute_metrics(gts, p)
        assert m["per_class"]["rice"]["AP50"] == pytest.approx(1.0)
        assert m["per_class"]["rice"]["AP50_voc"] == pytest.approx(1.0)
        assert m["per_class"]["rice"]["num_gt"] == 2 and m["per_class"]["rice"]["num_difficult"] == 1
    # a high-scoring detection on the difficult box is ignored, not a false positive
    top = [dict(p) for p in preds]
    top[1]["scores"] = np.array([0.5, 0.99, 0.5])
    assert compute_metrics(gts, top)["per_class"]["rice"]["AP50_voc"] == pytest.approx(1.0)
    plain = [{k: v for k, v in g.items() if k != "difficult"} for g in gts]
    assert compute_metrics(plain, missed)["per_class"]["rice"]["AP50_voc"] == pytest.approx(2 / 3)


def test_ap50_by_block_scores_each_block_of_images_alone():
    from agrinav.perception.bench import ap50_by_block

    gts = gt_case() + [dict(g, image_id=g["image_id"] + "2") for g in gt_case()]
    preds = as_predictions(gts)
    preds[2] = dict(preds[2], boxes=preds[2]["boxes"] + 100.0)  # the second block: image a2's boxes all wrong
    r = ap50_by_block(gts, preds, block=2)
    assert [b["images"] for b in r] == [[0, 2], [2, 4]]
    assert r[0]["AP50"] == pytest.approx(1.0) and r[0]["weed_AP50"] == pytest.approx(1.0)
    assert r[1]["AP50"] < 0.9 and r[1]["rice_AP50"] < 1.0
    whole = compute_metrics(gts, preds)["AP50"]
    assert r[1]["AP50"] < whole < r[0]["AP50"]  # the whole set lies between its blocks here
    assert [b["images"] for b in ap50_by_block(gts, preds, block=3)] == [[0, 3], [3, 4]]


def test_per_image_csv_names_an_archive_member_not_its_temporary_copy(tiny_model, tmp_path):
    """`agrinav eval --dataset voc:export.zip`: per_image.csv's file column is the member inside the zip (the
    temporary copy the images were read from is deleted when the process ends)."""
    import csv
    import zipfile

    from agrinav.perception.data import open_dataset, write_voc

    src = tmp_path / "voc"
    write_voc(open_dataset("synthetic:4:2:96"), src)
    z = tmp_path / "export.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in sorted(src.rglob("*")):
            if f.is_file():
                zf.write(f, f"set1/{f.relative_to(src)}")
    out = tmp_path / "e"
    assert cli.main(["eval", "--model", str(tiny_model), "--dataset", f"voc:{z}", "--out", str(out), "-q"]) == 0
    files = [r["file"] for r in csv.DictReader((out / "per_image.csv").open())]
    assert len(files) == 2 and all(f.startswith(f"{z}:set1/") for f in files)


def test_detect_coco_writes_prelabels_the_coco_reader_reads_back(tiny_model, tmp_path, capsys):
    """--coco: the frames as decoded (PNG) and annotations.json, read back by the COCO reader with the
    boxes, labels and scores of each frame's JSON; a second run into the same folder is refused."""
    from agrinav.perception.data import ReadParams, open_dataset

    paths = frames_as_png("synthetic:3:2:96", tmp_path)
    out = tmp_path / "det"
    assert cli.main(["detect", *paths, "--model", str(tiny_model), "--out", str(out), "--score-threshold", "0.0",
                     "--coco"]) == 0
    assert "as COCO" in capsys.readouterr().out and not (out / "voc").exists()
    back = {s.image_id: s for s in open_dataset(f"coco:{out / 'coco'}", params=ReadParams(keep_empty=True))}
    assert set(back) == {"img0", "img1"}
    for stem in ("img0", "img1"):
        d = json.loads((out / f"{stem}.json").read_text())
        b = back[stem]
        keep = [i for i, x in enumerate(d["xyxy"]) if x[2] - x[0] > 1 and x[3] - x[1] > 1]  # the readers drop <= 1 px
        assert keep and b.labels.tolist() == [d["labels"][i] for i in keep]
        assert np.allclose(b.boxes, [d["xyxy"][i] for i in keep], atol=0.011)
        assert (out / "coco" / "images" / f"{stem}.png").is_file() and b.width == 96
    assert cli.main(["detect", paths[0], "--model", str(tiny_model), "--out", str(out), "--coco"]) == 2
    assert "already holds a COCO folder" in capsys.readouterr().err
