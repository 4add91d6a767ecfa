"""Do a dataset's plants fit a detector's anchors at its input size?

``agrinav data fit SPEC [SPEC ...] --model M [--size S]`` (or ``--config RECIPE``: a training recipe's
model before any training) answers the first question to ask of your own
data before training or evaluating (YOLOv5 users know it as the anchor check's "best possible
recall"). Each box is scaled as the data layer resizes its image to the network input (no letterbox:
``S / W`` across, ``S / H`` down), and then:

- its **side** at the input, :math:`\\sqrt{w h}` px, binned by :data:`FIT_BINS_PX`;
- its **best anchor IoU**: the highest IoU of the box with any of the model's anchors at that input
  size. With the IoU assigner (the spec's), a box whose best IoU is below the matcher's positive
  threshold (the model's ``fg_iou_threshold``, 0.5 by default) gets no ordinary positive anchor: only
  the low-quality rule gives it its best anchors (ties included), and such boxes are the ones a
  detector learns worst (docs/MODELS.md, "Anchors and anchor coverage"). ``covered`` is the share of
  boxes with an anchor at or above the threshold. A model with the ATSS assigner picks its positives
  by each box's own IoU statistics instead; the figure then only says how well the anchors' shapes
  match the boxes, and the command says so.

Difficult boxes (VOC ``difficult``, COCO ``iscrowd``, the generator's plants reaching in from the
frame's edge) are trained as ordinary boxes by default (``data.ignore_difficult: false``) but ignored
by the evaluation: ``covered`` counts every box, ``covered_ordinary`` leaves them out.

The figures come from :func:`agrinav.perception.models.anchors.anchor_coverage` and the model's own
:class:`~agrinav.perception.models.anchors.AnchorGenerator`; ``fit.png`` draws the sides per class with
each pyramid level's anchor sizes. Plants below the smallest anchor that no anchor covers want a model
trained at a larger input (``model.input_size``; ``--size`` here shows how the fit would change) or
with smaller anchors (``model.options.anchor_base_scale``, ``anchor_sizes``, or a stride-4 level as in
``train_bundled_p2``); plants above the largest, a smaller input. Running trained weights at another
size than they were trained at usually scores worse (docs/MODEL_CARD.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from agrinav.labels import CLASS_NAMES
from agrinav.perception.data.stats import side_bin_range, side_bins

#: px; edges of the box-side bins at the network input
FIT_BINS_PX = (8.0, 16.0, 32.0, 64.0, 128.0, 256.0)


def scaled_boxes(dataset, size) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each sample's boxes at a ``size`` input (S, or (h, w)), as the data layer resizes without letterbox,
    and its labels."""
    h_in, w_in = (size, size) if isinstance(size, (int, float)) else (size[0], size[1])
    boxes, labels = [], []
    for s in dataset.samples:
        b = np.asarray(s.boxes, np.float64).reshape(-1, 4).copy()
        b[:, 0::2] *= w_in / float(s.width)
        b[:, 1::2] *= h_in / float(s.height)
        boxes.append(b)
        labels.append(np.asarray(s.labels, np.int64).reshape(-1))
    return boxes, labels


def box_fit(dataset, model, size=None, edges: Sequence[float] = FIT_BINS_PX) -> dict:
    """How the boxes of ``dataset`` fit the anchors of ``model`` (a dense detector of ours: it has an
    ``anchor_generator``) at input ``size`` (default the model's). Returns ``{"input_size", "threshold",
    "assigner", "strides", "anchor_sizes" (px per level), "boxes", "covered", "difficult",
    "covered_ordinary" (difficult boxes left out), "median_best_iou", "per_class": {name: {"boxes",
    "covered", "median_side_px", "sides_px" (percentiles 5, 25, 50, 75, 95)}}, "by_side": [{"side_px",
    "boxes", "difficult", "covered"}]}``; the per-box figures are computed once, with the model's
    matcher threshold."""
    import torch

    from agrinav.perception.models.anchors import anchor_coverage, best_anchor_iou

    gen = getattr(model, "anchor_generator", None)
    if gen is None or not hasattr(gen, "for_image_size"):
        raise ValueError(f"{type(model).__name__} has no anchor generator of AgriNav's (torchvision's RetinaNet "
                         f"baseline is not covered)")
    size = size or getattr(model, "config", {}).get("input_size", 512)
    h_in, w_in = (size, size) if isinstance(size, (int, float)) else (size[0], size[1])
    params = getattr(model, "params", None)
    thr = float(getattr(params, "fg_iou_threshold", 0.5))
    assigner = str(getattr(params, "assigner", "iou"))
    anchors = gen.for_image_size(int(h_in), int(w_in))
    boxes, labels = scaled_boxes(dataset, (h_in, w_in))
    tb = [torch.as_tensor(b, dtype=torch.float32) for b in boxes]
    cov = anchor_coverage(tb, anchors, [torch.as_tensor(lab) for lab in labels], thr)
    all_b = np.concatenate(boxes) if boxes else np.zeros((0, 4))
    all_l = np.concatenate(labels) if labels else np.zeros(0, np.int64)
    hard = np.concatenate([np.asarray(s.difficult, bool).reshape(-1) for s in dataset.samples]) \
        if dataset.samples else np.zeros(0, bool)
    best = best_anchor_iou(torch.as_tensor(all_b, dtype=torch.float32), anchors).numpy() if len(all_b) else np.zeros(0)
    side = np.sqrt(np.clip(all_b[:, 2] - all_b[:, 0], 0, None) * np.clip(all_b[:, 3] - all_b[:, 1], 0, None))
    per_class = {}
    for lab, name in CLASS_NAMES.items():
        m = all_l == lab
        per_class[name] = {"boxes": int(m.sum()),
                           "covered": float((best[m] >= thr).mean()) if m.any() else None,
                           "median_side_px": float(np.median(side[m])) if m.any() else None,
                           "sides_px": [round(float(v), 1) for v in np.percentile(side[m], (5, 25, 50, 75, 95))]
                           if m.any() else None}
    bins = side_bins(all_b, edges)
    by_side = [{"side_px": side_bin_range(k, edges), "boxes": int((bins == k).sum()),
                "difficult": int((hard & (bins == k)).sum()),
                "covered": float((best[bins == k] >= thr).mean()) if (bins == k).any() else None}
               for k in range(len(edges) + 1)]
    ordinary = ~hard
    return {"input_size": size, "threshold": thr, "assigner": assigner,
            "strides": [int(v) for v in gen.params.strides],
            "anchor_sizes": [[round(float(x), 1) for x in lvl] for lvl in gen.params.level_sizes()],
            "boxes": cov["n"], "covered": None if not cov["n"] else cov["covered"],
            "difficult": int(hard.sum()),
            "covered_ordinary": float((best[ordinary] >= thr).mean()) if ordinary.any() else None,
            "median_best_iou": None if not cov["n"] else cov["median_best_iou"],
            "per_class": per_class, "by_side": by_side, "sides": side.tolist(), "labels": all_l.tolist(),
            "best_iou": best.tolist()}


def fit_text(name: str, r: dict) -> str:
    """The printed summary of one :func:`box_fit` report, with advice where the fit is poor (more than 5 %
    of the boxes beyond the anchors' range with no anchor at the threshold)."""
    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f} %"

    smallest = min(min(lvl) for lvl in r["anchor_sizes"])
    largest = max(max(lvl) for lvl in r["anchor_sizes"])
    lines = [f"{name}: {r['boxes']} boxes at a {r['input_size']} px input: {pct(r['covered'])} have an anchor at "
             f"IoU >= {r['threshold']:g} (anchors {smallest:g}-{largest:g} px)"
             + (f"; without the {r['difficult']} difficult boxes, which evaluation ignores, "
                f"{pct(r['covered_ordinary'])}" if r["difficult"] else "")]
    if not r["boxes"]:
        return lines[0]
    if r["assigner"] == "atss":
        lines.append("  this model assigns anchors by ATSS (each box's own IoU statistics), not by the IoU "
                     "threshold: the figures say how well the anchors' shapes and sizes match the boxes")
    for cname, c in r["per_class"].items():
        if c["boxes"]:
            p5, _, p50, _, p95 = c["sides_px"]
            lines.append(f"  {cname}: {c['boxes']} boxes, side {p50:g} px median ({p5:g}-{p95:g} px for 90 %), "
                         f"{pct(c['covered'])} covered")
    lines.append("  by side at the input: " + ", ".join(
        (f"{lo:g}-{hi:g} px" if hi is not None else f"{lo:g}+ px") + f" {b['boxes']}"
        + (f" ({b['difficult']} difficult)" if b["difficult"] else "") + f" {pct(b['covered'])} covered"
        for b in r["by_side"] if b["boxes"] for lo, hi in [b["side_px"]]))
    sides, best = np.asarray(r["sides"]), np.asarray(r["best_iou"])
    uncovered = (best < r["threshold"]) & (sides > 0)
    small = float((uncovered & (sides < smallest)).mean())
    big = float((uncovered & (sides > largest)).mean())
    if small > 0.05:
        lines.append(f"  {pct(small)} of the boxes are smaller than the smallest anchor ({smallest:g} px) and have no "
                     f"anchor at IoU >= {r['threshold']:g}: train at a larger input (model.input_size; --size "
                     f"shows the fit there) or with smaller anchors (model.options.anchor_base_scale or "
                     f"anchor_sizes; train_bundled_p2 adds a stride-4 level), or, for photos larger than the "
                     f"input, train and detect on tiles (tiles:GRID:SPEC and --tiles GRID; check a grid with "
                     f"agrinav data fit tiles:GRID:SPEC)")
    if big > 0.05:
        lines.append(f"  {pct(big)} of the boxes are larger than the largest anchor ({largest:g} px) and have no "
                     f"anchor at IoU >= {r['threshold']:g}: train at a smaller input or with larger anchors"
                     + ("; for tiles, a coarser grid (larger tiles), and detect with the whole frame in the merge "
                        "(detect / eval --tiles keep it unless --no-whole-frame), which sees these plants whole"
                        if str(name).startswith("tiles:") else ""))
    return "\n".join(lines)


def plot_fit(reports: dict[str, dict], path: str | Path) -> Path:
    """``fit.png``: per dataset, a histogram of box sides at the input per class (log scale), with each
    pyramid level's anchor sizes shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(reports)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.8 * n), squeeze=False)
    for ax, (name, r) in zip(axes[:, 0], reports.items()):
        sides, labels = np.asarray(r["sides"]), np.asarray(r["labels"])
        pos = sides[sides > 0]
        if len(pos):
            bins = np.geomspace(max(1.0, pos.min() * 0.9), pos.max() * 1.1, 40)
            for lab, cname in CLASS_NAMES.items():
                m = (labels == lab) & (sides > 0)
                if m.any():
                    ax.hist(sides[m], bins=bins, alpha=0.6, label=f"{cname} ({int(m.sum())})")
        for k, (stride, lvl) in enumerate(zip(r["strides"], r["anchor_sizes"])):
            for j, size in enumerate(lvl):  # one line per anchor size: levels that share sizes stay apart
                ax.axvline(size, color=f"C{k + 2}", lw=1.5, ls=("-", "--", ":")[k % 3],
                           label=f"anchors at stride {stride} ({', '.join(f'{v:g}' for v in lvl)} px)" if j == 0
                           else None)
        ax.set_xscale("log")
        every = [v for lvl in r["anchor_sizes"] for v in lvl] + (pos.tolist() if len(pos) else [])
        ax.set_xlim(min(every) * 0.8, max(every) * 1.25)  # the anchors and the boxes in view
        from matplotlib.ticker import LogLocator, ScalarFormatter

        ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(f"box side at the {r['input_size']} px input, px (sqrt of w x h)")
        ax.set_ylabel("boxes")
        covered = "n/a" if r["covered"] is None else f"{100 * r['covered']:.1f} %"
        ax.set_title(f"{name}: {covered} covered at IoU >= {r['threshold']:g}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``agrinav data fit SPEC [SPEC ...] --model M``: the boxes' fit to the model's anchors (module
    docstring); ``--out DIR`` writes ``fit.json`` and ``fit.png``."""
    from agrinav.config import int_at_least
    from agrinav.perception.data import open_dataset, parse_class_map
    from agrinav.perception.detect import MODEL_HELP, load_detector

    prog = prog or "python -m agrinav.perception.data fit"
    ap = argparse.ArgumentParser(
        prog=prog,
        description="How the boxes of one or more datasets fit a detector's anchors at its input size: each "
                    "box's side at the input and whether some anchor overlaps it at the matcher's positive "
                    "IoU (the model's, 0.5 by default), the share a detector can learn as ordinary positives.",
        epilog=f"Example: {prog} voc:/data/rice --model bundled --out runs/fit; {prog} voc:/data/rice --config "
               "train_bundled --size 768 shows the fit of a model you would train at 768 px. "
               "docs/DATASETS.md (\"Do the plants fit the anchors?\").")
    ap.add_argument("specs", nargs="+", metavar="SPEC",
                    help="dataset specs: voc:PATH, coco:PATH, cwfid:PATH[:train|test], synthetic:SEED:COUNT[:SIZE], "
                         "tiles:GRID:SPEC (does a grid bring the plants into the anchors?)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--model", default=None, help=MODEL_HELP + " (default bundled)")
    which.add_argument("--config", default=None, metavar="RECIPE",
                       help="instead of weights, a training recipe (a YAML file or a shipped name such as "
                            "train_lightweight): its model's anchors at its CPU input size, before any training")
    ap.add_argument("--size", type=int_at_least(32, "--size", unit="px"), default=None,
                    help="a square network input size to fit at, px (default: the model's own, which may be "
                         "[h, w]); not for an .onnx model, whose graph takes one size")
    ap.add_argument("--out", default=None, help="also write fit.json and fit.png into this folder")
    ap.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                    help="map an unknown class name to rice, weed or ignore (repeatable)")
    ap.add_argument("--skip-bad", action="store_true", help="skip bad files (counted) instead of stopping")
    a = ap.parse_args(argv)
    if a.out and Path(a.out).exists() and not Path(a.out).is_dir():
        ap.error(f"--out {a.out}: exists and is not a folder")
    if a.config:
        from agrinav.perception.train import build_from_config, load_config, shipped_config

        path = a.config if Path(a.config).is_file() or len(Path(a.config).parts) > 1 else shipped_config(a.config)
        cfg = load_config(path)
        model, model_size, what = build_from_config(cfg, cfg.model.input_size, init=False), cfg.model.input_size, \
            f"--config {a.config}"
    else:
        det = load_detector(a.model or "bundled")
        model, model_size, what = det.model, det.input_size, f"--model {a.model or 'bundled'}"
    if a.size and not a.config and getattr(det, "session", None) is not None and a.size != det.input_size:
        ap.error(f"--size {a.size}: {a.model} is an ONNX graph for {det.input_size} px inputs")
    if len(set(a.specs)) < len(a.specs):
        ap.error("a dataset spec is given twice")
    cmap = parse_class_map(a.class_map, "--class-map") or None
    reports = {}
    for spec in a.specs:
        ds = open_dataset(spec, skip_bad=a.skip_bad, class_map=cmap)
        if ds.report and ds.report.counts:
            print(f"{spec}: not counted, as the reader dropped them: {ds.report.summary()}")
        try:
            reports[spec] = box_fit(ds, model, a.size or model_size)
        except ValueError as e:
            ap.error(f"{what}: {e}")
        print(fit_text(spec, reports[spec]))
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        slim = {k: {kk: vv for kk, vv in r.items() if kk not in ("sides", "labels", "best_iou")}
                for k, r in reports.items()}
        (out / "fit.json").write_text(json.dumps({"model": what.split(" ", 1)[1], "sets": slim}, indent=1))
        plot_fit(reports, out / "fit.png")
        print(f"wrote {out / 'fit.json'} and {out / 'fit.png'}")
    return 0
