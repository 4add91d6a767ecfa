"""Detection benchmark: bundled-model accuracy, onnxruntime speed, ExGR baseline, model latency.

``bench_detection(out_dir="docs")`` measures, on the machine it runs on:

- accuracy of the model (default ``"bundled"``) on a synthetic test set from a seed no training run
  uses (``synthetic:999:1000``; the spread of AP50 over its five blocks of 200 images says how much
  a 200-image test set's figure moves by chance) and, when ``$AGRINAV_DATA_DIR`` is set, on the CWFID test split
  (21 images, image 28 in test only): COCO AP / AP50 / AP75 / AP25 per class, VOC AP50, the relaxed
  IoU 0.25 share (:mod:`agrinav.perception.evaluate`), detections at score >= 0.01;
- onnxruntime frames per second at 512 x 512 input (raw head outputs; ``threads`` intra-op threads,
  batch 1, after warm-up) and end to end (pre-processing + onnxruntime + post-processing), for the
  float model and its static INT8 copy (with the INT8 AP50 loss on the first 50 synthetic test images);
- the ExGR colour-index baseline (``agrinav.perception.data.exgr.exgr_baseline``, modes ``all_weed``
  and ``row``) against the CNN on the same synthetic images;
- the models helper's ``latency_table`` (PyTorch CPU latency of every architecture) when available.

Writes ``<out_dir>/bench_detection.json`` and ``<out_dir>/BENCH_DETECTION.md``. The 1-minute load average
before and after is recorded: on a shared CPU it explains slow runs.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from agrinav.perception.data.stats import SIDE_BINS_PX, side_bin_range, side_bins

log = logging.getLogger("agrinav.perception.bench")

SPEC_NUMBERS = {
    "lightweight_192_cpu": {"mAP50": 0.124, "rice_AP50": 0.247, "weed_AP50": 0.0,
                            "source": "spec Table 'Lightweight Model Detection Results' (VOC mAP@0.5, own test split)"},
    "weeddet_authors_public": {"AP50": 0.104, "source": "AgriNav authors' public WeedDet validation AP50 (their published detection code, as reported in the project's research notes)"},
    "weeddet_cross_dataset": {"mAP50": "< 0.01", "precision50": 0.004, "fraction_pred_iou25": 0.056,
                              "source": "spec 'Issues with mAP validation' (1,347 images, other annotation style)"},
}


def _summary(m: dict) -> dict:
    pc = m["per_class"]
    return {"AP": m["AP"], "AP50": m["AP50"], "AP75": m["AP75"], "AP25": m["AP25"], "mAP50_voc": m["mAP50_voc"],
            "rice_AP50": pc["rice"]["AP50"], "weed_AP50": pc["weed"]["AP50"],
            "rice_AP50_voc": pc["rice"]["AP50_voc"], "weed_AP50_voc": pc["weed"]["AP50_voc"],
            "num_images": m["num_images"], "num_gt": {k: v["num_gt"] for k, v in pc.items()},
            "num_difficult": {k: v.get("num_difficult", 0) for k, v in pc.items()},
            "relaxed": m["relaxed"], "ranking_bound": m.get("ranking_bound")}


def _error_shares(ds, preds, groups, min_score: float, iou: float) -> dict:
    """:func:`agrinav.perception.evaluate.error_shares` of a dataset's samples and their predictions (in
    the samples' order), ``groups(sample)`` naming the group of each of a sample's boxes."""
    from agrinav.perception.evaluate import error_shares

    gts = [{"image_id": i, "boxes": s.boxes, "labels": s.labels,
            "difficult": getattr(s, "difficult", None) if getattr(s, "difficult", None) is not None
            else np.zeros(len(s.labels), bool)} for i, s in enumerate(ds.samples)]
    return error_shares(gts, [{**p, "image_id": i} for i, p in enumerate(preds)],
                        [groups(s) for s in ds.samples], min_score, iou)


def errors_by_form(ds, preds, min_score: float = 0.3, iou: float = 0.5) -> dict:
    """:func:`_error_shares` per plant form of a synthetic set (``meta["box_kinds"]``: rice, grass,
    broadleaf, sedge), difficult boxes in a row of their own whatever their form. The four shares
    right_class, other_class_only, loose_only and missed add up to 1."""
    def forms(s):
        hard = getattr(s, "difficult", None)
        return ["difficult (any form)" if hard is not None and hard[i] else str(kind)
                for i, kind in enumerate(s.meta.get("box_kinds", []))]
    return _error_shares(ds, preds, forms, min_score, iou)


def errors_by_side(ds, preds, min_score: float = 0.3, iou: float = 0.5, edges=SIDE_BINS_PX) -> list[dict]:
    """:func:`_error_shares` per bin of box side, the square root of the box's area in the image's
    pixels (bins between ``edges``; difficult boxes counted in their bin, their share given), finest
    first: where small plants stop being found."""
    rows = _error_shares(ds, preds, lambda s: side_bins(s.boxes, edges).tolist(), min_score, iou)
    return [{"side_px": side_bin_range(k, edges), **r} for k, r in sorted(rows.items())]


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def e2e_fps(det, size: int = 512, runs: int = 30, warmup: int = 3, image_hw=(512, 512), frame=None) -> dict:
    """Frames/s of the spraying path's detector call on one HxWx3 uint8 ``frame`` (resized to
    ``image_hw``; default random pixels): preprocess, inference, decoding and NMS at the detection node's
    settings (SPRAY_SCORE_THRESHOLDS: rice >= 0.05, weed >= tau_weed; up to SPRAY_MAX_CANDIDATES candidates and
    SPRAY_MAX_DETECTIONS boxes). A frame with plants in it is the honest one: NMS has work to do."""
    import cv2
    import torch

    from agrinav.labels import RICE, WEED
    from agrinav.perception.detect import preprocess
    from agrinav.perception.thresholds import SPRAY_MAX_CANDIDATES, SPRAY_MAX_DETECTIONS, SPRAY_SCORE_THRESHOLDS

    if frame is None:
        frame = np.random.default_rng(0).integers(0, 255, (*image_hw, 3), dtype=np.uint8)
    frame = cv2.resize(np.ascontiguousarray(frame), (image_hw[1], image_hw[0]), interpolation=cv2.INTER_LINEAR)
    thr = dict(SPRAY_SCORE_THRESHOLDS)
    run = det.batch_predictor(thr, SPRAY_MAX_DETECTIONS, candidate_limit=SPRAY_MAX_CANDIDATES)
    for _ in range(warmup):
        out = run(torch.from_numpy(preprocess(frame, size))[None])
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        out = run(torch.from_numpy(preprocess(frame, size))[None])
        ts.append(time.perf_counter() - t)
    ts = np.asarray(ts)
    return {"fps": float(1.0 / ts.mean()), "ms_mean": float(ts.mean() * 1e3), "ms_p50": float(np.median(ts) * 1e3),
            "frame": list(image_hw), "input": size, "thresholds": {"rice": thr[RICE], "weed": thr[WEED]},
            "boxes_out": int(len(out[0]["labels"]))}


def ap50_by_block(gts: list, preds: list, block: int = 200) -> list[dict]:
    """COCO AP50 (mean and per class) of consecutive blocks of ``block`` images (the last block may be
    shorter): the spread says how much the same measurement on a smaller test set moves by chance."""
    from agrinav.perception.evaluate import compute_metrics

    out = []
    for i in range(0, len(gts), block):
        m = compute_metrics(gts[i:i + block], preds[i:i + block])
        out.append({"images": [i, min(i + block, len(gts))], "AP50": m["AP50"],
                    "rice_AP50": m["per_class"]["rice"]["AP50"], "weed_AP50": m["per_class"]["weed"]["AP50"]})
    return out


def bench_detection(out_dir: str | Path = "docs", model: str = "bundled", synthetic: str = "synthetic:999:1000",
                    fps_size: int = 512, threads: int = 2, fps_runs: int = 50, int8: bool = True,
                    latency: bool = True, cwfid: bool = True) -> dict:
    """Run the benchmark (module docstring); returns the results dict (also written as JSON + Markdown)."""
    import onnxruntime as ort
    import torch

    from agrinav.perception import data as dl
    from agrinav.perception.detect import load_detector, load_onnx_detector
    from agrinav.perception.evaluate import (compute_metrics, evaluate_model, ground_truth, path_outcomes,
                                             path_predictions)
    from agrinav.perception.export import DEFAULT_CALIB, check_onnx, export_onnx, onnx_fps, quantize_int8
    from agrinav.machine import machine_description

    t_start = time.time()
    res: dict = {"machine": {"description": machine_description(), "platform": platform.platform(),
                             "processor": platform.processor() or platform.machine(),
                             "cpu_count": os.cpu_count(), "torch": torch.__version__, "onnxruntime": ort.__version__,
                             "load_avg_1min_start": _load()},
                 "model": model, "spec": SPEC_NUMBERS}
    det = load_detector(model)
    det.torch_model("the benchmark (it exports the model at its own sizes)")
    size = det.input_size
    res["model_meta"] = {k: det.meta.get(k) for k in ("recipe", "input_size", "epoch", "val", "train_sets")}
    res["model_meta"]["name"] = det.model.name
    res["model_meta"]["parameters"] = int(sum(p.numel() for p in det.model.parameters()))
    res["model_meta"]["config"] = det.model.config

    # accuracy on synthetic
    ds = dl.open_dataset(synthetic)
    t = time.time()
    # the evaluation's detections, and the deployment call's (spec thresholds, as agrinav detect) for the
    # per-box and per-detection outcomes, from one forward pass
    preds, spec_preds = path_predictions(det, [ds], "spec", size,
                                         also={"score_threshold": 0.01, "max_detections": 100}, also_size=size)
    m = compute_metrics(ground_truth([ds]), preds, with_ranking_bound=True)
    eval_s = round(time.time() - t, 1)
    # every box counts (the target's protocol) ...
    gts = [{**g, "difficult": np.zeros(len(g["labels"]), bool)} for g in ground_truth([ds])]
    m_voc, m = m, compute_metrics(gts, preds, with_ranking_bound=True)
    res["synthetic"] = {"dataset": synthetic, "protocol": "every box counts", **_summary(m), "eval_s": eval_s,
                        **path_outcomes(gts, spec_preds)}
    res["synthetic"]["by_form"] = errors_by_form(ds, preds)
    res["synthetic"]["by_side"] = errors_by_side(ds, preds)
    if len(gts) > 200:
        res["synthetic"]["blocks_of_200"] = ap50_by_block(gts, preds, 200)
    # ... and the VOC / COCO protocol with the generator's difficult boxes ignored
    res["synthetic_difficult_ignored"] = {"dataset": synthetic, "protocol": "difficult boxes ignored",
                                          **_summary(m_voc), **path_outcomes(ground_truth([ds]), spec_preds)}
    log.info("synthetic %s: AP50 %.4f (difficult ignored: %.4f)", synthetic, m["AP50"] or 0.0, m_voc["AP50"] or 0.0)

    # CWFID test split
    data_dir = os.environ.get("AGRINAV_DATA_DIR")
    if cwfid and data_dir and (Path(data_dir) / "cwfid").is_dir():
        spec = f"cwfid:{Path(data_dir) / 'cwfid'}:test"
        cds = dl.open_dataset(spec, params=dl.ReadParams(keep_empty=True))  # as agrinav eval reads it
        cpreds, cspec = path_predictions(det, [cds], "spec", size,
                                         also={"score_threshold": 0.01, "max_detections": 100}, also_size=size)
        cgts = ground_truth([cds])
        mc = compute_metrics(cgts, cpreds, with_ranking_bound=True)
        res["cwfid_test"] = {"dataset": "cwfid:$AGRINAV_DATA_DIR/cwfid:test", **_summary(mc),
                             **path_outcomes(cgts, cspec)}
        log.info("CWFID test: weed AP50 %.4f", mc["per_class"]["weed"]["AP50"] or 0.0)
    else:
        res["cwfid_test"] = {"not_measured": "AGRINAV_DATA_DIR is not set (or has no cwfid/)"}

    # ExGR baseline on the same synthetic images
    from agrinav.perception.data.exgr import exgr_baseline

    res["exgr_vs_cnn"] = {"dataset": synthetic, "cnn": {"AP50": m["AP50"], "rice_AP50": m["per_class"]["rice"]["AP50"],
                                                         "weed_AP50": m["per_class"]["weed"]["AP50"]}}
    for mode in ("all_weed", "row"):
        dets = exgr_baseline(ds, mode=mode)
        p = [{"image_id": g["image_id"], "boxes": np.asarray(d["boxes"], float).reshape(-1, 4),
              "scores": np.asarray(d["scores"], float).reshape(-1), "labels": np.asarray(d["labels"]).reshape(-1)}
             for g, d in zip(gts, dets)]
        me = compute_metrics(gts, p)
        res["exgr_vs_cnn"][f"exgr_{mode}"] = {"AP50": me["AP50"], "rice_AP50": me["per_class"]["rice"]["AP50"],
                                              "weed_AP50": me["per_class"]["weed"]["AP50"]}

    # onnxruntime speed at fps_size, fp32 and int8
    with tempfile.TemporaryDirectory() as tmp:
        f32 = Path(tmp) / f"model_{fps_size}.onnx"
        export_onnx(det.model, f32, fps_size, det.meta)
        chk = check_onnx(det.model, f32, fps_size)
        onnx_res = {"input": [1, 3, fps_size, fps_size], "threads": threads, "max_abs_diff_vs_torch": chk["max_abs_diff"],
                    "fp32": onnx_fps(f32, fps_size, threads=threads, runs=fps_runs),
                    "fp32_1thread": onnx_fps(f32, fps_size, threads=1, runs=max(10, fps_runs // 2))}
        od = load_onnx_detector(f32, threads=threads)
        onnx_res["fp32_end_to_end"] = e2e_fps(od, fps_size, runs=max(10, fps_runs // 2),
                                              frame=ds.load_image(0))
        onnx_res["fp32_end_to_end"]["frame_source"] = f"{synthetic}, image 0, resized"
        if int8:
            q = Path(tmp) / f"model_{fps_size}_int8.onnx"
            quantize_int8(f32, q, fps_size, mode="static", calib=DEFAULT_CALIB)
            onnx_res["int8_static"] = onnx_fps(q, fps_size, threads=threads, runs=fps_runs)
            # accuracy loss at the model's own input size
            f32s = Path(tmp) / "model_native.onnx"
            qs = Path(tmp) / "model_native_int8.onnx"
            export_onnx(det.model, f32s, size, det.meta)
            quantize_int8(f32s, qs, size, mode="static", calib=DEFAULT_CALIB)
            sub = ds.subset(range(min(50, len(ds))))
            a, _ = evaluate_model(None, [sub], size=size, predictor=load_onnx_detector(f32s).batch_predictor(0.01, 100))
            b, _ = evaluate_model(None, [sub], size=size, predictor=load_onnx_detector(qs).batch_predictor(0.01, 100))
            onnx_res["int8_accuracy"] = {"dataset": f"{synthetic} (first {len(sub)} images)", "fp32_AP50": a["AP50"],
                                         "int8_AP50": b["AP50"], "AP50_loss": (a["AP50"] or 0) - (b["AP50"] or 0),
                                         "fp32_weed_AP50": a["per_class"]["weed"]["AP50"],
                                         "int8_weed_AP50": b["per_class"]["weed"]["AP50"]}
    res["onnxruntime"] = onnx_res
    log.info("onnxruntime %dx%d: %.1f FPS fp32", fps_size, fps_size, onnx_res["fp32"]["fps"])

    if latency:
        try:
            from agrinav.perception.models import latency_table

            res["latency_table"] = (latency_table(sizes=(512,), n=3, threads=threads)
                                    + latency_table(sizes=(512,), n=3, threads=threads, channels_last=True))
        except Exception as e:  # optional: the models helper's table
            res["latency_table"] = {"not_measured": f"{type(e).__name__}: {e}"}
    res["machine"]["load_avg_1min_end"] = _load()
    res["bench_s"] = round(time.time() - t_start, 1)
    targets = {
        "synthetic_mAP50>=0.90": (res["synthetic"]["AP50"] or 0) >= 0.90,
        "cwfid_weed_AP50>=0.6": (res["cwfid_test"].get("weed_AP50") or 0) >= 0.6 if "weed_AP50" in res["cwfid_test"] else None,
        f"onnxruntime_{fps_size}x{fps_size}_fps>=30": onnx_res["fp32"]["fps"] >= 30.0,
    }
    res["targets_met"] = targets
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_detection.json").write_text(json.dumps(_plain(res), indent=2))
    (out / "BENCH_DETECTION.md").write_text(markdown(res))
    return res


def _plain(o):
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def _f(v, nd: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    return f"{v:.{nd}f}"


def markdown(res: dict) -> str:
    """The benchmark as a Markdown page."""
    s, c, o = res["synthetic"], res["cwfid_test"], res["onnxruntime"]
    mm = res["model_meta"]
    where = res["machine"].get("description") or f"a {res['machine'].get('cpu_count')}-core CPU"  # older jsons
    lines = [
        "# Detection benchmark",
        "",
        f"Generated by `agrinav.perception.bench.bench_detection()` on {where} "
        f"(torch {res['machine']['torch']}, onnxruntime {res['machine']['onnxruntime']}; "
        f"1-min load average {res['machine']['load_avg_1min_start']} at start, "
        f"{res['machine']['load_avg_1min_end']} at end: other jobs shared the CPU). Took {res['bench_s']} s.",
        "",
        f"Model: `{res['model']}` = {mm['name']} ({mm['parameters']:,} parameters), input {mm['input_size']}, "
        f"recipe `{mm.get('recipe')}`, epoch {mm.get('epoch')}.",
        "",
        "## Accuracy (COCO AP via pycocotools; detections with score >= 0.01, 100 per image)",
        "",
        "| test set | images | AP@[.5:.95] | AP50 | AP75 | AP25 | rice AP50 | weed AP50 | VOC mAP50 | preds at IoU>=0.25 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    sv = res.get("synthetic_difficult_ignored")
    sets = [(f"`{s['dataset']}`, every box", s)]
    if sv:
        sets.append((f"`{s['dataset']}`, difficult boxes ignored ({sv['num_difficult']['rice']} rice, "
                     f"{sv['num_difficult']['weed']} weed)", sv))
    sets.append(("CWFID test (`cwfid:$AGRINAV_DATA_DIR/cwfid:test`)", c))
    for name, r in sets:
        if "not_measured" in r:
            lines.append(f"| {name} | not measured: {r['not_measured']} | | | | | | | | |")
            continue
        lines.append(f"| {name} | {r['num_images']} | {_f(r['AP'])} | {_f(r['AP50'])} | {_f(r['AP75'])} | "
                     f"{_f(r['AP25'])} | {_f(r['rice_AP50'])} | {_f(r['weed_AP50'])} | {_f(r['mAP50_voc'])} | "
                     f"{_f(r['relaxed']['fraction_pred_iou25'])} |")
    bounded = [(name, r) for name, r in sets if r.get("ranking_bound")]
    if bounded:
        lines += ["", "What re-scoring these same detections could reach (`ranking_bound`, DETECTION.md): the AP50 "
                      "of an oracle re-ranking (the detections that take a box move above all others), and the "
                      "recall ceiling, the share of a class's boxes that some detection of that class overlaps at "
                      "IoU >= 0.5, which no re-scoring raises:", "",
                  "| test set | AP50 | oracle re-ranking: AP50 | rice | weed | recall ceiling: rice | weed |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in bounded:
            rb = r["ranking_bound"]
            lines.append(f"| {name} | {_f(r['AP50'])} | {_f(rb['AP50'])} | {_f(rb['per_class']['rice']['AP50'])} | "
                         f"{_f(rb['per_class']['weed']['AP50'])} | {_f(rb['recall_ceiling']['rice'])} | "
                         f"{_f(rb['recall_ceiling']['weed'])} |")
    with_errors = [(name, r) for name, r in sets if r.get("errors")]
    if with_errors:
        from agrinav.perception.evaluate import floor_text

        lines += ["", f"What became of each box at the deployment thresholds (`errors`, DETECTION.md; the model "
                      f"called as `agrinav detect` calls it, the same forward pass post-processed again: score >= "
                      f"{floor_text(with_errors[0][1]['errors'])}, up to 100 per image; IoU 0.5; boxes are not matched one to "
                      "one; each row adds up to 1):", "",
                  "| test set | boxes | found, right class | found as the other class only | loose box only | missed |",
                  "|---|---|---|---|---|---|"]
        for name, r in with_errors:
            for k, e in r["errors"].items():
                lines.append(f"| {name}: {k} | {e['boxes']} | {_f(e['right_class'])} | {_f(e['other_class_only'])} | "
                             f"{_f(e['loose_only'])} | {_f(e['missed'])} |")
    with_kinds = [(name, r) for name, r in sets if r.get("detections")]
    if with_kinds:
        from agrinav.perception.evaluate import DETECTION_KINDS

        lines += ["", "What each detection at those scores is (`detections`, DETECTION.md: true, or the first that "
                      "applies of a duplicate, on a difficult box, on a plant of the other class at IoU >= 0.5, "
                      "loose on its class or the other (IoU 0.25-0.5), background):", "",
                  "| test set | detections | " + " | ".join(k.replace("_", " ") for k in DETECTION_KINDS) + " |",
                  "|---|---|" + "---|" * len(DETECTION_KINDS)]
        for name, r in with_kinds:
            for k, e in r["detections"].items():
                if not e["detections"]:
                    continue
                lines.append(f"| {name}: {k} | {e['detections']} | "
                             + " | ".join(_f(e[x]) for x in DETECTION_KINDS) + " |")
    if s.get("blocks_of_200"):
        bl = s["blocks_of_200"]
        v = [b["AP50"] for b in bl]
        lines += ["", f"The same `{s['dataset']}` (every box) in consecutive blocks of 200 images, each scored "
                      f"alone: AP50 {', '.join(_f(x) for x in v)} (from {_f(min(v))} to {_f(max(v))}; weed "
                      f"{_f(min(b['weed_AP50'] for b in bl))} to {_f(max(b['weed_AP50'] for b in bl))}). A 200-image "
                      "test set's figure moves by that much by chance, so differences between models smaller than "
                      "that need the whole set."]
    if s.get("by_form"):
        lines += ["", f"Where the synthetic errors are (`{s['dataset']}`, detections with score >= "
                      f"{next(iter(s['by_form'].values()))['min_score']}; IoU >= 0.5 with the right class, else IoU >= 0.5 "
                      "with the other class only, else only a looser box (IoU 0.25-0.5), else nothing at IoU >= 0.25; "
                      "each row adds up to 1):", "",
                  "| plant form | boxes | found, right class | found as the other class only | loose box only | missed |",
                  "|---|---|---|---|---|---|"]
        for k, r in s["by_form"].items():
            lines.append(f"| {k} | {r['boxes']} | {_f(r['right_class'])} | {_f(r['other_class_only'])} | "
                         f"{_f(r.get('loose_only'))} | {_f(r['missed'])} |")
    if s.get("by_side"):
        lines += ["", f"The same by box side (the square root of the box's area, in the {s['dataset']} images' "
                      "pixels; difficult boxes counted in their bin, their share in the last column):", "",
                  "| box side, px | boxes | found, right class | found as the other class only | loose box only | "
                  "missed | difficult |", "|---|---|---|---|---|---|---|"]
        for r in s["by_side"]:
            lo, hi = r["side_px"]
            side = f"{lo:g}-{hi:g}" if hi is not None else f">= {lo:g}"
            lines.append(f"| {side} | {r['boxes']} | {_f(r['right_class'])} | {_f(r['other_class_only'])} | "
                         f"{_f(r['loose_only'])} | {_f(r['missed'])} | {_f(r['difficult'])} |")
    if sv:
        lines += ["", "Difficult boxes (Pascal VOC's flag, COCO's crowd regions: not counted, detections on them "
                      "neither right nor wrong): the generator marks a plant whose base is outside the image or "
                      "that is at least 75 % hidden by plants in front (DATASETS.md). The target is judged on "
                      "every box."]
    lines += [
        "",
        "\"preds at IoU>=0.25\": share of detections at the deployment thresholds (rice 0.25, weed 0.15) whose best "
        "IoU with a ground-truth box of the same class is >= 0.25 (the spec's relaxed figure; its WeedDet: 0.056).",
        "",
        "## Speed (onnxruntime, CPU, batch 1)",
        "",
        "| model | input | threads | FPS | ms / frame (mean) | ms (p90) |",
        "|---|---|---|---|---|---|",
        f"| fp32 raw outputs | {o['input'][2]}x{o['input'][3]} | {o['threads']} | {_f(o['fp32']['fps'], 1)} | "
        f"{_f(o['fp32']['ms_mean'], 1)} | {_f(o['fp32']['ms_p90'], 1)} |",
        f"| fp32 raw outputs | {o['input'][2]}x{o['input'][3]} | 1 | {_f(o['fp32_1thread']['fps'], 1)} | "
        f"{_f(o['fp32_1thread']['ms_mean'], 1)} | {_f(o['fp32_1thread']['ms_p90'], 1)} |",
        f"| fp32 end to end, the spraying path's call (a synthetic frame at 512x512: resize + normalise + "
        f"onnxruntime + decode + NMS at rice >= {o['fp32_end_to_end']['thresholds']['rice']}, "
        f"weed >= {o['fp32_end_to_end']['thresholds']['weed']}; {o['fp32_end_to_end']['boxes_out']} boxes out) | "
        f"{o['fp32_end_to_end']['input']} | {o['threads']} | {_f(o['fp32_end_to_end']['fps'], 1)} | "
        f"{_f(o['fp32_end_to_end']['ms_mean'], 1)} | |",
    ]
    if "int8_static" in o:
        lines.append(f"| int8 static QDQ raw outputs | {o['input'][2]}x{o['input'][3]} | {o['threads']} | "
                     f"{_f(o['int8_static']['fps'], 1)} | {_f(o['int8_static']['ms_mean'], 1)} | "
                     f"{_f(o['int8_static']['ms_p90'], 1)} |")
    lines += ["", f"ONNX vs PyTorch max abs difference: {o['max_abs_diff_vs_torch']:.2e}."]
    if "int8_accuracy" in o:
        a = o["int8_accuracy"]
        lines += ["", f"INT8 accuracy ({a['dataset']}, difficult boxes ignored): AP50 {_f(a['fp32_AP50'])} (fp32) -> {_f(a['int8_AP50'])} "
                      f"(int8), loss {_f(a['AP50_loss'])}; weed AP50 {_f(a['fp32_weed_AP50'])} -> {_f(a['int8_weed_AP50'])}."]
    e = res["exgr_vs_cnn"]
    lines += ["", f"## ExGR colour baseline vs CNN (`{e['dataset']}`, COCO AP50)", "",
              "| detector | mAP50 | rice AP50 | weed AP50 |", "|---|---|---|---|"]
    for k, lab in (("cnn", "CNN (this model)"), ("exgr_all_weed", "ExGR, every blob a weed"),
                   ("exgr_row", "ExGR + crop-row lines (blob on a row = rice)")):
        r = e[k]
        lines.append(f"| {lab} | {_f(r['AP50'])} | {_f(r['rice_AP50'])} | {_f(r['weed_AP50'])} |")
    lt = res.get("latency_table")
    if isinstance(lt, list) and lt:
        keys = list(lt[0].keys())
        lines += ["", "## PyTorch CPU latency per architecture (`agrinav.perception.models.latency_table`)", "",
                  "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        for r in lt:
            lines.append("| " + " | ".join(_f(r[k], 2) if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")
    elif isinstance(lt, dict):
        lines += ["", f"PyTorch latency table: {lt.get('not_measured')}"]
    sp = res["spec"]
    lines += ["", "## The spec's numbers, for comparison (not measured here)", "",
              f"- Lightweight CNN-FPN at 192x192 on CPU: mAP50 {sp['lightweight_192_cpu']['mAP50']}, rice AP50 "
              f"{sp['lightweight_192_cpu']['rice_AP50']}, weed AP50 {sp['lightweight_192_cpu']['weed_AP50']} (their data).",
              f"- The authors' public WeedDet: val AP50 ~{sp['weeddet_authors_public']['AP50']}.",
              f"- WeedDet across datasets: mAP50 {sp['weeddet_cross_dataset']['mAP50']}, precision at IoU 0.5 "
              f"{sp['weeddet_cross_dataset']['precision50']}, predictions overlapping GT at IoU 0.25: "
              f"{sp['weeddet_cross_dataset']['fraction_pred_iou25']}.",
              "", "## Targets", ""]
    for k, v in res["targets_met"].items():
        lines.append(f"- {k}: {'met' if v else ('not measured' if v is None else 'NOT met')}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m agrinav.perception.bench [--out docs] [--model bundled]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m agrinav.perception.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs", help="where bench_detection.json and BENCH_DETECTION.md go")
    ap.add_argument("--model", default="bundled", help="weights path (.pt), 'bundled' or 'bundled-accurate'")
    ap.add_argument("--synthetic", default="synthetic:999:1000", help="synthetic test set spec")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    ap.add_argument("--no-latency", action="store_true", help="skip the per-architecture PyTorch latency table")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    res = bench_detection(a.out, a.model, a.synthetic, threads=a.threads, latency=not a.no_latency)
    print(json.dumps(res["targets_met"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
