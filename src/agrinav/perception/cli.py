"""Detection subcommands: ``train``, ``eval``, ``detect``, ``export``, ``calibrate``.

The top-level ``agrinav`` CLI calls :func:`register` with its ``add_subparsers()`` object; each
subcommand stores its handler as ``args.func`` (``handler(args) -> int`` exit code). Standalone:
``python -m agrinav.perception.cli train --config ...``.

Exit codes: 0 success; 2 bad input (config, dataset, image, model file), with one line on stderr naming
the file / key and the problem; 1 an export whose check failed or another runtime failure.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from agrinav.config import int_at_least
from agrinav.perception.detect import MODEL_HELP, TTA_MODES

log = logging.getLogger("agrinav.perception.cli")

DATASET_HELP = ("dataset spec: voc:PATH, coco:PATH (annotations json or folder), cwfid:PATH[:train|test], "
                "synthetic:SEED:COUNT[:SIZE], or tiles:GRID:SPEC (the overlapping tiles of SPEC's images, each "
                "its own image; GRID 2x2, 3x2@0.25, 640px)")
TILES_HELP = ("run the model on the overlapping tiles of each image and merge their boxes onto it (class-wise NMS; "
              "a tile's box cut by an inner tile edge left to the neighbour): GRID as COLSxROWS or SIZEpx, "
              "optionally @OVERLAP (default 0.2), e.g. 2x2, 3x2@0.25, 640px; for large photos whose plants "
              "the resize to the network's input makes too small; use a model trained on such tiles "
              "(data.train tiles:GRID:SPEC; docs/DETECTION.md, 'Large images: tiles')")
TTA_CHOICES = TTA_MODES
TTA_HELP = ("flip test-time augmentation: also run the model on the mirrored image (hflip: 2 passes a frame) or on "
            "its three mirror images (flips: 4 passes) and average each anchor's scores and boxes before NMS; "
            "flips adds 1.9 points of AP50 to bundled on synthetic:999:1000 and 6.6 on the CWFID test photos, at about "
            "4x the time (docs/DETECTION.md, 'Test-time augmentation'); "
            "for offline evaluation and pre-labels, not the spraying path (default none)")


def _whole_frame(args) -> bool:
    """``not --no-whole-frame``; the option alone, without ``--tiles``, is refused (it would do nothing)."""
    if args.no_whole_frame and args.tiles is None:
        from agrinav.perception.detect import DetectError

        raise DetectError("--no-whole-frame only applies with --tiles GRID")
    return not args.no_whole_frame


def _tile_grid(text: str) -> str:
    from agrinav.perception.data.tiles import parse_tiles

    try:
        parse_tiles(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text
CLASS_MAP_HELP = ("map a class name of the dataset's files that the defaults do not know to rice, weed or ignore "
                  "(its boxes dropped and counted), e.g. --class-map 'plant_A=rice' --class-map stone=ignore (repeatable)")
WEIGHTS_HELP = ("weights file (best.pt / model.pt / last.pt) or a bundled model: 'bundled' (fast) or "
                "'bundled-accurate' (docs/MODEL_CARD.md); not an .onnx (its weights are what is exported)")


def _input_errors() -> tuple:
    from agrinav.config import ConfigError
    from agrinav.perception.detect import DetectError
    from agrinav.perception.models import ModelError
    from agrinav.perception.train import TrainInputError

    errs = [ConfigError, TrainInputError, DetectError, ModelError]
    try:
        from agrinav.perception.data import DatasetError

        errs.append(DatasetError)
    except Exception:  # data layer missing: its errors cannot occur
        pass
    return tuple(errs)


def _fail(cmd: str, msg: str, code: int) -> int:
    msg = " ".join(str(msg).split())
    print(f"agrinav {cmd}: error: {msg}", file=sys.stderr)
    return code


def _guard(cmd: str, fn, args) -> int:
    try:
        return fn(args)
    except _input_errors() as e:
        return _fail(cmd, e, 2)
    except KeyboardInterrupt:
        out = getattr(args, "out", None) if cmd == "train" else None
        resume = (f"; the last finished epoch is kept: continue with the same command and --resume"
                  f"{f' (--out {out})' if out else ''}") if cmd == "train" else ""
        return _fail(cmd, f"interrupted{resume}", 130)
    except Exception as e:
        from agrinav.perception.export import ExportError

        if isinstance(e, ExportError):
            return _fail(cmd, e, 1)
        raise


MIN_INPUT_SIZE = 32  # px; the coarsest feature stride: a smaller input has no P5 cell
_positive_int = int_at_least(1)
_input_size = int_at_least(MIN_INPUT_SIZE, unit="px")


def _number(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {v!r}") from None


def _tolerance(v: str) -> float:
    import math

    x = _number(v)
    if not (math.isfinite(x) and x >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {v}")
    return x


def _nms_iou(v: str) -> float:
    x = _number(v)
    if not 0.0 < x <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {v}")
    return x


def _unit_float(v: str) -> float:
    x = _number(v)
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {v}")
    return x


def _config_path(arg: str) -> str:
    """``--config`` as given when it is a file or a path; else a shipped recipe's name (``train_weeddet``,
    ``train_lightweight.yaml``) resolved to its file; else ConfigError listing the shipped recipes."""
    from agrinav.config import ConfigError
    from agrinav.perception.train import shipped_config, shipped_configs

    p = Path(arg)
    if p.is_file() or len(p.parts) > 1:
        return arg
    try:
        return str(shipped_config(arg))
    except ConfigError:
        import difflib

        names = shipped_configs()
        close = difflib.get_close_matches(arg.removesuffix(".yaml"), names, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        main = [n for n in names if not n.startswith("train_bundled_")]  # the stages of the bundled model aside
        raise ConfigError("", f"{arg}: no such file, nor a shipped recipe; {hint}the recipes: {', '.join(main)} "
                              f"(and the bundled model's stages, train_bundled_*)") from None


def _class_map_override(entries: list[str]) -> dict:
    """``--class-map NAME=LABEL`` entries -> {NAME: LABEL} (checked; the recipe's data.class_map is kept)."""
    from agrinav.perception.data.sample import parse_class_map

    parse_class_map(entries, "--class-map")  # refuses a bad entry, naming the option
    return {name.strip(): value.strip() for name, _, value in (str(e).rpartition("=") for e in entries)}


def _setup_logging(args) -> None:
    """Show the detection commands' INFO lines (epoch summaries, skips) unless ``agrinav --log-level``
    says otherwise (``-v``: debug): through the root handlers the top-level ``agrinav`` CLI installed, or
    through our own stderr handler when run standalone."""
    root = logging.getLogger()
    log_ = logging.getLogger("agrinav.perception")
    given = getattr(args, "log_level", None)
    if getattr(args, "verbose", False) or given == "debug":
        level = logging.DEBUG
    else:
        level = getattr(logging, given.upper()) if given else logging.INFO
    if not root.handlers and not logging.getLogger("agrinav").handlers and not log_.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
        log_.addHandler(h)
        log_.propagate = False
    log_.setLevel(level)


# ------------------------------------------------------------------------------------------ handlers


def cmd_train(args) -> int:
    from agrinav.perception.train import load_config, train

    _setup_logging(args)
    path = _config_path(args.config)
    cfg = load_config(path, args.set or [])
    if args.class_map:
        cfg.data.class_map = {**cfg.data.class_map, **_class_map_override(args.class_map)}
        cfg.data.validate()
    out = args.out or str(Path("runs") / "train" / Path(path).stem)
    summary = train(cfg, out, resume=args.resume, device=args.device, skip_bad=args.skip_bad,
                    stop_after_epoch=getattr(args, "stop_after_epoch", None))
    best = summary.get("best", {})
    value = best.get("value")
    if not best:
        chosen = ""
    elif best.get("metric") == "last":
        chosen = " (the last epoch, as eval.select: last asks)"
    elif isinstance(value, (int, float)) and best.get("epoch") is not None:
        chosen = f" (best epoch {best['epoch']}, {best.get('metric')} {value:.4f})"
    else:
        chosen = f" (the last epoch: no {best.get('metric')} was measured to choose by)"
    print(f"trained {summary.get('epochs_done')} epochs -> {out}/model.pt" + chosen
          + (f"; {summary['stop_reason']}" if summary.get("stop_reason") else "")
          + (f"; skipped {summary['skipped']} bad samples (see {out}/skipped.json)" if summary.get("skipped") else ""))
    return 0


def cmd_data(args) -> int:
    from agrinav.perception.data.__main__ import main as data_main

    return data_main([args.command, *args.rest], prog="agrinav data")


def cmd_eval(args) -> int:
    from agrinav.perception.evaluate import run_eval

    _setup_logging(args)
    m = run_eval(args.model, args.dataset, args.out, size=args.size, device=args.device, skip_bad=args.skip_bad,
                 batch_size=args.batch_size, score_threshold=args.score_threshold,
                 max_detections=args.max_detections, progress=not args.quiet, every_box=args.every_box,
                 pre_nms_top_k=args.pre_nms_top_k, class_map=args.class_map, nms_iou=args.nms_iou,
                 outcomes=args.outcomes, draw=args.draw, tiles=args.tiles, whole_frame=_whole_frame(args),
                 tta=args.tta)

    def f(v):
        return "n/a" if v is None else f"{v:.4f}"

    pc = m["per_class"]
    print(f"AP {f(m['AP'])}  AP50 {f(m['AP50'])}  AP75 {f(m['AP75'])}  AP25 {f(m['AP25'])}  "
          f"rice AP50 {f(pc['rice']['AP50'])}  weed AP50 {f(pc['weed']['AP50'])}  "
          f"(VOC mAP50 {f(m['mAP50_voc'])}; {m['num_images']} images; {m['protocol']}"
          + (f"; tiles {m['tiles']['grid']}{'' if m['tiles']['whole_frame'] else ', no whole frame'}" if m.get("tiles")
             else "") + (f"; tta {m['tta']}" if m.get("tta", "none") != "none" else "") + ") -> "
          f"{Path(args.out) / 'metrics.json'}"
          + (f"; skipped {len(m['skipped'])} bad samples" if m.get("skipped") else ""))
    rb = m.get("ranking_bound")
    if rb:
        print(f"ranking_bound: an oracle re-ranking of these detections gives AP50 {f(rb['AP50'])}  "
              f"rice {f(rb['per_class']['rice']['AP50'])}  weed {f(rb['per_class']['weed']['AP50'])}; "
              f"recall ceiling at IoU 0.5 rice {f(rb['recall_ceiling']['rice'])}  "
              f"weed {f(rb['recall_ceiling']['weed'])}")
    ops = {k: v.get("operating_points") for k, v in pc.items() if v.get("operating_points")}
    if ops:
        def point(o, *keys):
            return ", ".join(f"{k[0].upper()} {f(o[k])}" for k in keys) if o else "n/a"

        print("operating points (IoU 0.5; per_class.<name>.operating_points):")
        for k, o in ops.items():
            d, b = o["at_deployment"], o["best_f1"]
            p9 = o.get("precision_0.9")
            print(f"  {k}: at {f(d['score']) if d else 'n/a'} {point(d, 'precision', 'recall')}; best F1 "
                  f"{f(b['f1']) if b else 'n/a'} at {f(b['score']) if b else 'n/a'} ({point(b, 'precision', 'recall')}); "
                  f"precision >= 0.9 from {f(p9['score']) + ' (R ' + f(p9['recall']) + ')' if p9 else 'no threshold'}")
    err = m.get("errors")
    if err:
        from agrinav.perception.evaluate import floor_text

        def pct(v):
            return "n/a" if v is None else f"{100 * v:.1f} %"

        print(f"errors (what became of each box, {m['outcomes']} detections at score >= {floor_text(err)}, IoU 0.5; "
              f"errors.png):")
        for k, v in err.items():
            print(f"  {k} ({v['boxes']} boxes): found {pct(v['right_class'])}, only as the other class "
                  f"{pct(v['other_class_only'])}, only loosely {pct(v['loose_only'])}, missed {pct(v['missed'])}")
        dets = {k: v for k, v in (m.get("detections") or {}).items() if v["detections"]}
        if dets:
            print("detections (what each detection at those scores is):")
        for k, v in dets.items():
            print(f"  {k} ({v['detections']} detections): true {pct(v['true'])}, duplicate {pct(v['duplicate'])}, "
                  f"on the other class {pct(v['other_class'])}, loose {pct(v['loose'])}, loose on the other class "
                  f"{pct(v['loose_other_class'])}, background {pct(v['background'])}"
                  + (f", on a difficult box {pct(v['on_difficult'])}" if v["on_difficult"] else ""))
    lr = m.get("labelling_rank")
    if lr:
        def share(v):
            return "n/a" if v is None else f"{100 * v:.1f} %"

        print(f"labelling rank (as agrinav detect --rank ranks frames, of the {m['outcomes']} call's detections): "
              f"uncertainty vs errors per frame, Spearman {f(lr['spearman'])}; the {lr['top_frames']} most uncertain "
              f"of {lr['frames']} frames hold {share(lr['errors_in_top'])} of the errors (at most "
              f"{share(lr['best'])}; by the number of detections alone: {f(lr['by_detections']['spearman'])}, "
              f"{share(lr['by_detections']['errors_in_top'])})")
    if m.get("worst_images"):
        print(f"drawn: the {len(m['worst_images'])} images with the most errors -> {Path(args.out) / 'worst'}")
    elif args.draw:
        print(f"drawn: none (no image has an error at the {m['outcomes']} call's floors)")
    return 0


def cmd_detect(args) -> int:
    from agrinav.perception.detect import run_detect

    _setup_logging(args)
    skipped: list = []
    res = run_detect(args.images, args.model, args.out, score_threshold=args.score_threshold,
                     skip_bad=args.skip_bad, skipped=skipped, voc=args.voc, every=args.every,
                     progress=not args.quiet, exif_orient=args.exif_orient, rank=args.rank, coco=args.coco,
                     tiles=args.tiles, whole_frame=_whole_frame(args), tta=args.tta)
    for r in res:
        n_r = sum(1 for v in r["labels"] if v == 1)
        n_w = sum(1 for v in r["labels"] if v == 2)
        print(f"{r['image']}: {n_r} rice, {n_w} weed")
    print(f"-> {args.out}" + (f"; skipped {len(skipped)} unreadable images (or too small for --tiles; see {Path(args.out) / 'skipped.json'})"
                              if skipped else "")
          + (f"; as Pascal VOC: {Path(args.out) / 'voc'} (voc:{Path(args.out) / 'voc'})" if args.voc else "")
          + (f"; as COCO: {Path(args.out) / 'coco'} (coco:{Path(args.out) / 'coco'})" if args.coco else ""))
    if args.rank:
        from agrinav.perception.uncertainty import rank_rows

        print(f"to label first (all of them, most uncertain first: {Path(args.out) / 'rank.csv'}):")
        for t in rank_rows(res)[:5]:
            print(f"  {t['rank']}. {t['image']}{'' if t['frame'] == '' else ' frame ' + str(t['frame'])}: "
                  f"{t['uncertainty']:.1f} bits, {t['unsure']} boxes under 0.5, {t['twins']} weed boxes with a rice twin")
    return 0


def cmd_export(args) -> int:
    from agrinav.perception.export import run_export

    _setup_logging(args)
    rep = run_export(args.model, args.out, args.format, int8=args.int8, int8_mode=args.int8_mode, size=args.size,
                     tolerance=args.tolerance, opset=args.opset, calib=args.calib, eval_set=args.eval_set,
                     threads=args.threads, class_map=args.class_map, skip_bad=args.skip_bad)
    print(f"{rep['onnx']}: opset {rep['opset']}, input {rep['input_size']}, "
          f"max |onnxruntime - torch| = {rep['check']['max_abs_diff']:.2e} (tolerance {rep['check']['tolerance']:g}), "
          f"{rep['fps_fp32']['fps']:.1f} FPS")
    if "int8" in rep:
        q = rep["int8"]
        acc = q.get("accuracy")
        print(f"{q['file']}: int8 {q['mode']}, {q['fps']['fps']:.1f} FPS"
              + (f", AP50 {acc['fp32']['AP50']:.4f} -> {acc['int8']['AP50']:.4f} on {acc['eval_set']}" if acc else ""))
    print(f"report: {rep['onnx']}.json")
    return 0


def cmd_calibrate(args) -> int:
    import torch

    from agrinav.perception.detect import load_detector, onnx_refused
    from agrinav.perception.models.calibrate import calibrate_file

    _setup_logging(args)
    torch.set_num_threads(args.threads)
    if str(args.model).lower().endswith(".onnx"):
        raise onnx_refused(args.model, "calibrate")
    det = load_detector(args.model)  # weights, a training checkpoint (last.pt) or a bundled model, as detect reads them
    out, n = calibrate_file(args.model, args.data, args.out, images=args.images, batch_size=args.batch_size,
                            level_norms=args.level_norms, class_map=args.class_map,
                            loaded=(det.model.to(memory_format=torch.contiguous_format), det.meta))
    print(f"{out}: head BatchNorms of {args.model} re-estimated on {n} images"
          f"{' (one per pyramid level)' if args.level_norms else ''}")
    return 0


# ------------------------------------------------------------------------------------------ parsers


def register(subparsers) -> None:
    """Add ``data``, ``train``, ``eval``, ``detect``, ``export`` and ``calibrate`` to an argparse subparsers
    object."""
    fmt = argparse.RawDescriptionHelpFormatter

    from agrinav.perception.data.__main__ import COMMANDS, PROG, __doc__ as data_usage

    p = subparsers.add_parser(
        "data", formatter_class=fmt,
        help="prepare detection data: consolidate VOC archives, the statistics table, seeded splits, synthetic "
             "images, near-duplicate and box checks",
        description="Prepare detection data (docs/DATASETS.md). Each command has its own --help "
                    "(agrinav data split --help):\n" + data_usage.replace(PROG, "agrinav data").replace("``", ""))
    p.add_argument("command", choices=COMMANDS, help="the data command")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="its arguments")
    p.set_defaults(func=lambda a: _guard("data", cmd_data, a))

    p = subparsers.add_parser(
        "train", help="train a rice/weed detector from a recipe config", formatter_class=fmt,
        description="Train a rice/weed detector. Recipes ship in agrinav/configs/: train_weeddet.yaml (WeedDet, "
                    "SGD 0.01, cosine warm restarts, 600x1000), train_baseline.yaml (torchvision RetinaNet, "
                    "SGD 0.001, StepLR), train_lightweight.yaml (the spec's 5-stage CNN-FPN as its layer table gives it: 10.4M parameters, not the 1.68M it claims; Adam 5e-4, cosine), "
                    "train_bundled.yaml (the bundled model).",
        epilog="Writes config.yaml, last.pt (resumable checkpoint), best.pt, model.pt, train_log.csv, "
               "train_curves.png, summary.json under --out.\n"
               "Example: agrinav train --config train_lightweight --set epochs=2 "
               "--set data.train=[synthetic:0:64]\n"
               "Distillation: --set distill.teacher=PATH (a larger model on the same anchors, e.g. bundled-accurate "
               "for a bundled-shaped student) adds its scores and boxes to the labels (docs/DETECTION.md, "
               "'Knowledge distillation')")
    p.add_argument("--config", required=True,
                   help="recipe YAML (TrainConfig; unknown keys are refused), or a shipped recipe's name "
                        "(train_weeddet, train_baseline, train_lightweight, train_bundled, ...)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override a config value, e.g. --set optim.lr=0.001 --set data.train=[voc:/data/rice] "
                        "(repeatable)")
    p.add_argument("--out", help="run directory (default runs/train/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                   help=CLASS_MAP_HELP + "; added to the recipe's data.class_map")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None,
                   help="where to train (default: the config's device, normally auto = CUDA if available)")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip corrupt images / bad annotations (counted, listed in skipped.json) instead of "
                        "stopping with an error")
    p.add_argument("--stop-after-epoch", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=lambda a: _guard("train", cmd_train, a))

    p = subparsers.add_parser(
        "eval", help="evaluate a detector: COCO AP, VOC AP50, relaxed IoU 0.25", formatter_class=fmt,
        description="Evaluate a detector on a dataset with pycocotools COCOeval (AP@[.5:.95], AP50, AP75, per "
                    "class), VOC all-point AP50 per class and the relaxed IoU 0.25 figures (AP25 and the share "
                    "of predictions overlapping a ground-truth box at IoU >= 0.25).",
        epilog="Writes under --out:\n"
               "  metrics.json     AP, AP50, AP75, AP25, mAP50_voc; per_class.<name>.{AP, AP50, AP75, AP25, AP50_voc,\n"
               "                   num_gt, num_difficult, num_pred, by_size, operating_points (thresholds from the PR\n"
               "                   curve: at deployment, best F1, precision >= 0.9)}; relaxed.*; ranking_bound.*\n"
               "                   (what re-scoring the same detections could reach); errors.<name>.* (each box:\n"
               "                   found, only as the other class - rice only as weed is what a rice veto would\n"
               "                   miss -, only loosely, missed) and detections.<name>.* (each detection: true,\n"
               "                   duplicate, on the other class, loose, background) for the --outcomes call;\n"
               "                   labelling_rank.* (how well detect --rank's uncertainty finds the frames with\n"
               "                   errors); worst_images (the drawings of worst/); tiles and tta (how the\n"
               "                   model ran: --tiles, --tta)\n"
               "  errors.png       those two tables as bars; pr_curves.png; per_image.csv (per image, to find the\n"
               "                   frames a model fails on, with each frame's uncertainty); predictions.json\n"
               "  worst/           NN_<image>.png: the --draw images with the most errors, drawn (the legend under\n"
               "                   each says how to read it)\n"
               "  coco/            ground_truth.json + detections.json: the same boxes as COCO files (pycocotools\n"
               "                   gives the same AP)\n"
               "Difficult boxes (VOC <difficult>1, COCO iscrowd, the synthetic generator's plants with their base "
               "out of view or 75 % hidden) are ignored, as in the VOC and COCO protocols, unless --every-box. "
               "docs/DETECTION.md (\"Evaluation\") explains every key.\n"
               "Example: agrinav eval --model bundled --dataset synthetic:999:200 --out runs/eval")
    p.add_argument("--model", required=True, help=MODEL_HELP)
    p.add_argument("--dataset", required=True, help=DATASET_HELP)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--size", type=_input_size, default=None,
                   help=f"network input size, px, >= {MIN_INPUT_SIZE} (default: the model's)")
    p.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                   help=CLASS_MAP_HELP)
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="where to run")
    p.add_argument("--batch-size", type=_positive_int, default=4, help="images per forward pass")
    p.add_argument("--score-threshold", type=_unit_float, default=0.01,
                   help="lowest score kept for the PR curve, in [0, 1] (default 0.01; deployment uses rice 0.25 / "
                        "weed 0.15)")
    p.add_argument("--max-detections", type=_positive_int, default=100, help="detections per image (COCO maxDets)")
    from agrinav.perception.evaluate import DETECTION_PATHS

    p.add_argument("--outcomes", choices=tuple(DETECTION_PATHS), default="spec",
                   help="whose detections errors.*, detections.* and errors.png describe (at the model's own "
                        "input size: the same forward pass post-processed again, a second pass if --size "
                        "differs): 'spec', the model called at the deployment thresholds (rice 0.25, weed "
                        "0.15, up to 100 per image, as agrinav detect), or 'spray', as the spraying path's "
                        "detection node calls it (rice from 0.05, weed 0.15, up to 1000: the rice its veto "
                        "sees)")
    p.add_argument("--pre-nms-top-k", type=_positive_int, default=None, metavar="N",
                   help="candidates kept per image before NMS (default: the model's, 3000)")
    p.add_argument("--nms-iou", type=_nms_iou, default=None, metavar="IOU",
                   help="NMS overlap in (0, 1] (default: the model's, the spec's 0.45); the spraying path keeps "
                        "the model's")
    p.add_argument("--skip-bad", action="store_true", help="skip bad samples (counted, listed in metrics.json)")
    p.add_argument("--every-box", action="store_true",
                   help="count difficult boxes as ordinary ground truth (default: ignore them, VOC / COCO protocol)")
    p.add_argument("--draw", type=int_at_least(0), default=8, metavar="N",
                   help="draw the N images with the most errors of the --outcomes call into worst/ (ground truth "
                        "dashed and coloured by what became of it, detections solid; 0: none; default 8)")
    p.add_argument("--tiles", type=_tile_grid, default=None, metavar="GRID",
                   help=TILES_HELP + "; every call runs tiled, so not with --outcomes spray (the spraying path's "
                        "node runs on whole frames)")
    p.add_argument("--no-whole-frame", action="store_true",
                   help="with --tiles: merge the tiles' boxes only (default: the whole frame's join them, for "
                        "plants larger than a tile)")
    p.add_argument("--tta", choices=TTA_CHOICES, default="none",
                   help=TTA_HELP + "; not with --outcomes spray (the spraying path's node runs one pass a frame)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=lambda a: _guard("eval", cmd_eval, a))

    p = subparsers.add_parser(
        "detect", help="detect rice and weeds in image files, folders of images or videos", formatter_class=fmt,
        description="Run a detector on images with the spec's deployment thresholds (rice 0.25, weed 0.15, NMS "
                    "0.45). The spray node's rice veto uses a lower rice threshold (detection.rice_threshold, "
                    "0.05): it sees more rice than these boxes show.",
        epilog="Writes <image>.json ({labels, names, scores, xyxy} in image pixels; with --tiles / --tta also "
               "tiles / tta, how the model ran), <image>_det.png and "
               "detections.json under --out (with --voc also voc/images and voc/annotations, with --coco coco/images and coco/annotations.json).\n"
               "A video's frames are written as <video>_f<frame>.json / _det.png, with frame and time_s.\n"
               "Example: agrinav detect field.jpg --model bundled --out runs/detect\n"
               "Video: agrinav detect row3.mp4 --every 15 --out runs/row3 (2 frames a second of a 30 fps video)\n"
               "Labelling next: agrinav detect frames/ --rank --voc --out runs/next, then label the frames at "
               "the top of runs/next/rank.csv first\n"
               "Pre-labelling: agrinav detect frames/*.jpg --voc --out runs/prelabel, correct "
               "runs/prelabel/voc in a VOC labelling tool, then train on voc:runs/prelabel/voc")
    p.add_argument("images", nargs="+",
                   help="image files (PNG, JPEG, ...), folders (their image files, sorted by name; not subfolders) "
                        "or videos (.mp4, .mov, .avi, .mkv, .webm, .m4v: see --every)")
    p.add_argument("--model", default="bundled", help=MODEL_HELP + " (default bundled)")
    p.add_argument("--out", default="runs/detect", help="output directory (default runs/detect)")
    p.add_argument("--score-threshold", type=_unit_float, default=None,
                   help="one threshold in [0, 1] for both classes instead of rice 0.25 / weed 0.15")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip unreadable images, and with --tiles frames too small for the grid (counted, listed in "
                        "skipped.json) instead of stopping at the first")
    p.add_argument("--voc", action="store_true",
                   help="also write the detections as a Pascal VOC folder under --out/voc (each image as "
                        "decoded, as PNG; one XML per image, scores in <agrinav_meta>): pre-labels for a labelling "
                        "tool, readable as voc:OUT/voc; refused if --out/voc already holds files")
    p.add_argument("--coco", action="store_true",
                   help="also write the detections as a COCO folder under --out/coco (images/ as decoded, PNG; "
                        "annotations.json, scores in each image's agrinav_meta): pre-labels for the labelling tools "
                        "that import COCO, readable as coco:OUT/coco; refused if --out/coco already holds files")
    p.add_argument("--every", type=int_at_least(1, "--every"), default=1,
                   help="of a video, run on frames 0, N, 2N, ... (default 1: every frame); each is written as "
                        "<video>_f<frame>")
    p.add_argument("--rank", action="store_true",
                   help="rank the frames for labelling: rank.csv lists them most uncertain first (the sum of the "
                        "binary entropy of their detections' scores, with the boxes under 0.5 and the weed boxes "
                        "that have a rice twin counted beside it); label the top of it first (docs/DETECTION.md)")
    p.add_argument("--exif-orient", action="store_true",
                   help="turn each image file as its EXIF orientation tag says before detecting (phone photos "
                        "stored sideways); boxes and outputs are then in the turned frame (default: the pixels "
                        "as stored, as the dataset readers take them)")
    p.add_argument("--tiles", type=_tile_grid, default=None, metavar="GRID", help=TILES_HELP)
    p.add_argument("--no-whole-frame", action="store_true",
                   help="with --tiles: merge the tiles' boxes only (default: the whole frame's join them, for "
                        "plants larger than a tile)")
    p.add_argument("--tta", choices=TTA_CHOICES, default="none", help=TTA_HELP)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=lambda a: _guard("detect", cmd_detect, a))

    p = subparsers.add_parser(
        "export", help="export a detector to ONNX (optionally INT8), checked against PyTorch", formatter_class=fmt,
        description="Export the raw head outputs (cls_logits, bbox_regression, anchors) to ONNX opset 17 with "
                    "torch.onnx.export; post-processing (sigmoid, thresholds, box decoding, NMS) stays outside "
                    "the graph. The file is checked against PyTorch (max abs diff; fails above --tolerance). "
                    "--int8 adds an onnxruntime-quantised copy and measures its AP50 loss and speed.",
        epilog="Example: agrinav export --model bundled --format onnx --int8 --out runs/export/bundled.onnx")
    p.add_argument("--model", required=True, help=WEIGHTS_HELP)
    p.add_argument("--format", default="onnx", choices=["onnx"], help="export format (onnx)")
    p.add_argument("--out", default=None, help="output .onnx file (default runs/export/<model>_<size>.onnx)")
    p.add_argument("--size", type=_input_size, default=None,
                   help=f"input size, px, >= {MIN_INPUT_SIZE} (default: the model's)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--tolerance", type=_tolerance, default=1e-3,
                   help="max |onnxruntime - torch| allowed, finite and >= 0 (default 1e-3)")
    p.add_argument("--int8", action="store_true", help="also write <out>_int8.onnx (onnxruntime quantisation)")
    p.add_argument("--int8-mode", choices=["static", "dynamic"], default="static",
                   help="static QDQ with calibration (default) or dynamic")
    p.add_argument("--calib", default=None,
                   help="static --int8 only: dataset spec whose images calibrate it (default synthetic:777:32, 32 "
                        "synthetic images; give images of your own field, e.g. voc:/data/rice_split/train: any "
                        "spec the readers take, so a VOC folder needs its XML too, though the boxes go unused)")
    p.add_argument("--eval-set", default=None,
                   help="--int8 only: dataset spec of the fp32-vs-int8 AP50 check (default synthetic:4242:40, 40 "
                        "synthetic images; '' = skip; give your own, e.g. voc:/data/rice_split/val)")
    p.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[], help=CLASS_MAP_HELP)
    p.add_argument("--threads", type=_positive_int, default=2, help="onnxruntime threads for the speed measurement")
    p.add_argument("--skip-bad", action="store_true",
                   help="leave bad files of --calib / --eval-set out (logged) instead of stopping; every image "
                        "of both is decoded before the export")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=lambda a: _guard("export", cmd_export, a))

    p = subparsers.add_parser(
        "calibrate", help="re-estimate a detector's head BatchNorm statistics (one set per pyramid level)",
        formatter_class=fmt,
        description="Re-estimate the running mean and variance of the head's BatchNorms as a plain average over "
                    "calibration images, every other layer unchanged (no training). With --level-norms the "
                    "shared head first gets one BatchNorm per pyramid level, so that each level is evaluated "
                    "with its own statistics, as it was trained (docs/MODELS.md, 'Per-level BatchNorm in the "
                    "head': it took the bundled model from AP50 0.776 to 0.827).",
        epilog="Writes the calibrated weights file; its meta records the calibration.\n"
               "Example: agrinav calibrate --model runs/my_run/model.pt --level-norms --data voc:/data/field/train "
               "--images 300 --out runs/my_run/model_levelbn.pt")
    p.add_argument("--model", required=True, help="weights file (model.pt / best.pt), 'bundled' or 'bundled-accurate'")
    p.add_argument("--data", action="append", required=True, metavar="DATASET",
                   help=DATASET_HELP + "; images of the kind the model trained on (repeatable)")
    p.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[], help=CLASS_MAP_HELP)
    p.add_argument("--images", type=_positive_int, default=None, help="at most this many images in all")
    p.add_argument("--batch-size", type=_positive_int, default=8, help="images per calibration batch")
    p.add_argument("--level-norms", action="store_true",
                   help="give the head one BatchNorm per pyramid level before calibrating")
    p.add_argument("--out", required=True, help="where the calibrated weights file goes")
    p.add_argument("--threads", type=_positive_int, default=2, help="torch CPU threads")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=lambda a: _guard("calibrate", cmd_calibrate, a))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="agrinav", description="AgriNav detection commands")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
