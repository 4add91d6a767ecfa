"""Measurements behind docs/MODELS.md: parameter counts, layer tables, anchor coverage, CPU latency.

Every number in the doc comes from one of these functions:

* :func:`parameter_table` - parameters per model and component;
* :func:`layer_table` - output shape and parameters of each block for one input size;
* :func:`coverage_table` - fraction of ground-truth boxes whose best anchor IoU >= 0.5, per anchor
  layout and input size, on a dataset spec such as ``"synthetic:0:200"`` (boxes scaled as the data
  layer's resize does: x * S / W, y * S / H);
* :func:`assignment_table` - what each anchor assigner (IoU thresholds, ATSS) gives the boxes of a
  dataset, by box side: positives per box, boxes left without one, the IoU of the positives;
* :func:`latency_table` - CPU forward latency (eval, ``no_grad``, ``torch.set_num_threads(threads)``).
"""

from __future__ import annotations

import logging
import statistics
import time
from typing import Iterable, Sequence

import torch
from torch import nn

from agrinav.perception.data.stats import SIDE_BINS_PX, side_bin_range, side_bins

from .anchors import AnchorGenerator, AnchorParams, anchor_coverage
from .layers import count_parameters

log = logging.getLogger("agrinav.perception.models.benchmark")

# anchor layouts compared in docs/MODELS.md (name -> AnchorParams kwargs); strides 8/16/32
ANCHOR_LAYOUTS: dict[str, dict] = {
    "spec 28/56/112 every level": {"sizes": ((28.0, 56.0, 112.0),) * 3},
    "spec sizes x S/192 every level": {"scale_with_input": 192.0, "sizes": ((28.0, 56.0, 112.0),) * 3},
    "octave base 2 (16-102 px)": {"base_scale": 2.0},
    "octave base 3 (24-152 px)": {"base_scale": 3.0},
    "octave base 4 RetinaNet (32-203 px)": {"base_scale": 4.0},
    "octave base 6 WeedDet (48-305 px)": {"base_scale": 6.0},
}


def _model_specs(models) -> list[tuple[str, str, dict]]:
    out = []
    for m in models:
        if isinstance(m, str):
            out.append((m, m, {}))
        else:
            label, name, kw = m
            out.append((label, name, dict(kw)))
    return out


def parameter_table(models: Iterable = ("weeddet", "lightweight", "lightweight_ds", "retinanet")) -> list[dict]:
    """[{"model", "backbone", "fpn", "head", "total"}]; ``models`` are names or (label, name, kwargs)."""
    from . import build_model

    rows = []
    for label, name, kw in _model_specs(models):
        m = build_model(name, **kw)
        rows.append({"model": label, **m.component_parameters()})
    return rows


def layer_table(name: str, size: int = 192, **kwargs) -> list[dict]:
    """[{"block", "out_shape", "params"}] for the main blocks of ``build_model(name, **kwargs)``."""
    from . import build_model

    m = build_model(name, **kwargs).eval()
    blocks: list[tuple[str, nn.Module]] = []
    if name == "retinanet":
        body = m.model.backbone.body
        blocks += [(f"backbone.{n}", c) for n, c in body.named_children()]
        blocks += [(f"fpn.inner_blocks.{i}", c) for i, c in enumerate(m.model.backbone.fpn.inner_blocks)]
        blocks += [(f"fpn.layer_blocks.{i}", c) for i, c in enumerate(m.model.backbone.fpn.layer_blocks)]
        blocks += [("fpn.extra_blocks (P6, P7)", m.model.backbone.fpn.extra_blocks)]
        blocks += [("head.classification_head", m.model.head.classification_head),
                   ("head.regression_head", m.model.head.regression_head)]
    else:
        bb = m.backbone
        if hasattr(bb, "stages"):
            blocks += [(f"backbone.stage{i + 1}", s) for i, s in enumerate(bb.stages)]
        else:
            blocks += [("backbone.stem", bb.stem)] + [(f"backbone.layer{i}", getattr(bb, f"layer{i}")) for i in range(1, 5)]
        blocks += [(f"fpn.lateral.{i}", c) for i, c in enumerate(m.fpn.lateral)]
        if m.fpn.output is not None:
            blocks += [(f"fpn.output.{i}", c) for i, c in enumerate(m.fpn.output)]
        blocks += [("head.cls_tower", m.head.cls_tower), ("head.reg_tower", m.head.reg_tower),
                   ("head.cls_out", m.head.cls_out), ("head.reg_out", m.head.reg_out)]
    shapes: dict[str, list] = {}
    hooks = []
    for label, mod in blocks:
        def hook(_m, _i, out, label=label):
            t = out if isinstance(out, torch.Tensor) else None
            if isinstance(out, (list, tuple)) and out and isinstance(out[0], torch.Tensor):
                t = out[0]
            if t is not None:
                shapes.setdefault(label, []).append(list(t.shape[1:]))
        hooks.append(mod.register_forward_hook(hook))
    with torch.no_grad():
        m(torch.zeros(1, 3, size, size))
    for h in hooks:
        h.remove()
    rows = []
    for label, mod in blocks:
        s = shapes.get(label, [])
        rows.append({"block": label, "out_shape": s[0] if len(s) == 1 else s, "params": count_parameters(mod)})
    return rows


def coverage_table(dataset: str = "synthetic:0:200", sizes: Sequence[int] = (192, 256, 512),
                   layouts: dict[str, dict] | None = None, iou_threshold: float = 0.5) -> list[dict]:
    """Anchor coverage per layout and input size: [{"layout", "size", "n", "covered", "rice", "weed",
    "median_best_iou"}], boxes from ``open_dataset(dataset)`` scaled to a square ``size`` input."""
    from agrinav.perception.data import open_dataset

    ds = open_dataset(dataset)
    layouts = ANCHOR_LAYOUTS if layouts is None else layouts
    rows = []
    for size in sizes:
        boxes, labels = [], []
        for s in ds.samples:
            b = torch.as_tensor(s.boxes, dtype=torch.float32).reshape(-1, 4).clone()
            b[:, 0::2] *= size / float(s.width)
            b[:, 1::2] *= size / float(s.height)
            boxes.append(b)
            labels.append(torch.as_tensor(s.labels, dtype=torch.int64))
        for name, kw in layouts.items():
            kw = dict(kw)
            ref = kw.pop("scale_with_input", None)
            if ref:  # sizes given for a reference input, scaled to this one
                kw["sizes"] = tuple(tuple(x * size / ref for x in lvl) for lvl in kw["sizes"])
            anchors = AnchorGenerator(AnchorParams(**kw)).for_image_size(size, size)
            cov = anchor_coverage(boxes, anchors, labels, iou_threshold)
            rows.append({"layout": name, "size": size, "n": cov["n"], "covered": cov["covered"],
                         "rice": cov["by_label"].get(1, float("nan")), "weed": cov["by_label"].get(2, float("nan")),
                         "median_best_iou": cov["median_best_iou"],
                         "uncovered_outside_1to2": cov["uncovered_outside_1to2"], "outside_1to2": cov["outside_1to2"]})
    return rows


def assignment_table(dataset: str = "synthetic:7:100", size: int = 512, assigners: Sequence[str] = ("iou", "atss"),
                     base_scale: float = 3.0, edges: Sequence[float] = SIDE_BINS_PX,
                     strides: Sequence[int] = (8, 16, 32)) -> list[dict]:
    """Anchor assignment per assigner and bin of box side (the square root of the box's area in the
    dataset image's pixels): [{"assigner", "side_px", "boxes", "positives_per_box", "without_positive",
    "median_positive_iou"}], boxes scaled to a square ``size`` input as the data layer does, octave
    anchors of ``base_scale`` at ``strides`` (8/16/32: the bundled layout; 4/8/16/32 with a P2 level),
    every box ordinary (none difficult). ``side_px`` [lo, hi] (hi None for the last bin)."""
    import numpy as np
    from torchvision.ops import box_iou

    from agrinav.perception.data import open_dataset

    from .matcher import MatcherParams, make_matcher, match_anchors

    ds = open_dataset(dataset)
    gen = AnchorGenerator(AnchorParams(strides=tuple(int(v) for v in strides), base_scale=base_scale))
    feats = [(-(-size // s), -(-size // s)) for s in gen.params.strides]
    anchors = gen(feats)
    per_level = [h * w * gen.num_anchors_per_location for h, w in feats]
    rows = []
    for name in assigners:
        matcher = make_matcher(MatcherParams(assigner=name), gen.num_anchors_per_location)
        n_pos, bins, pos_iou, pos_bin = [], [], [], []
        for s in ds.samples:
            b = torch.as_tensor(s.boxes, dtype=torch.float32).reshape(-1, 4)
            if not len(b):
                continue
            bs = b.clone()
            bs[:, 0::2] *= size / float(s.width)
            bs[:, 1::2] *= size / float(s.height)
            m = match_anchors(bs, anchors, matcher, per_level)
            counts = torch.bincount(m[m >= 0], minlength=len(b))
            n_pos.append(counts.numpy())
            bins.append(side_bins(b.numpy(), edges))
            idx = torch.nonzero(m >= 0).squeeze(1)
            pos_iou.append(box_iou(bs, anchors[idx])[m[idx], torch.arange(len(idx))].numpy())
            pos_bin.append(bins[-1][m[idx].numpy()])
        n_pos, bins = np.concatenate(n_pos), np.concatenate(bins)
        pos_iou, pos_bin = np.concatenate(pos_iou), np.concatenate(pos_bin)
        for k in range(len(edges) + 1):
            sel = bins == k
            if not sel.any():
                continue
            ious = pos_iou[pos_bin == k]
            rows.append({"assigner": name, "side_px": side_bin_range(k, edges),
                         "boxes": int(sel.sum()), "positives_per_box": float(n_pos[sel].mean()),
                         "without_positive": int((n_pos[sel] == 0).sum()),
                         "median_positive_iou": float(np.median(ious)) if len(ious) else float("nan")})
    return rows


def latency_table(sizes: Sequence[int] = (512,),
                  models: Iterable = ("weeddet", "lightweight", "lightweight_ds", "retinanet"),
                  n: int = 10, threads: int = 2, warmup: int = 2, channels_last: bool = False) -> list[dict]:
    """CPU forward latency, one image: [{"model", "size", "params", "threads", "memory", "n", "median_ms",
    "mean_ms", "min_ms", "postprocess_ms"}]. Eval mode, ``torch.no_grad``, ``torch.set_num_threads(threads)``
    (restored afterwards); ``channels_last``: weights and input in NHWC order ("memory" = nhwc, else nchw).
    Post-processing time is measured on the same untrained outputs."""
    from . import build_model

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    rows = []
    try:
        for label, name, kw in _model_specs(models):
            torch.manual_seed(0)
            m = build_model(name, **kw).eval()
            fmt = torch.channels_last if channels_last else torch.contiguous_format
            m = m.to(memory_format=fmt)
            for size in sizes:
                x = torch.randn(1, 3, size, size).contiguous(memory_format=fmt)
                with torch.no_grad():
                    for _ in range(warmup):
                        out = m(x)
                    times, post = [], []
                    for _ in range(n):
                        t0 = time.perf_counter()
                        out = m(x)
                        t1 = time.perf_counter()
                        m.postprocess(out)
                        t2 = time.perf_counter()
                        times.append((t1 - t0) * 1e3)
                        post.append((t2 - t1) * 1e3)
                rows.append({"model": label, "size": int(size), "params": count_parameters(m), "threads": threads,
                             "memory": "nhwc" if channels_last else "nchw", "n": n, "median_ms": statistics.median(times), "mean_ms": statistics.fmean(times),
                             "min_ms": min(times), "postprocess_ms": statistics.median(post)})
                log.info("latency %s @%d: %.1f ms", label, size, rows[-1]["median_ms"])
    finally:
        torch.set_num_threads(old)
    return rows


def markdown(rows: list[dict], floatfmt: str = "{:.3f}") -> str:
    """A list of dicts as a Markdown table."""
    if not rows:
        return ""
    keys = list(rows[0])
    def fmt(v):
        if isinstance(v, float):
            return floatfmt.format(v)
        if isinstance(v, int) and not isinstance(v, bool):
            return f"{v:,}"
        return str(v)
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def short_training_comparison(variants: dict[str, tuple[str, dict]] | None = None,
                              train: str = "synthetic:100:160", val: str = "synthetic:900:40", size: int = 256,
                              steps: int = 600, batch_size: int = 4, lr: float = 1e-3, seed: int = 0,
                              threads: int = 1) -> list[dict]:
    """Train each variant for ``steps`` Adam steps (no augmentation, cosine LR, clip 1.0) and report val AP50.

    A quick, like-for-like check that a loss/anchor option trains, not a substitute for the training
    recipe (agrinav.perception.train). Returns [{"variant", "model", "steps", "final_loss", "AP50",
    "AP50_rice", "AP50_weed", "seconds"}], AP from ``agrinav.perception.evaluate.evaluate_model``
    with score threshold 0.01.
    """
    from torch.utils.data import DataLoader

    from agrinav.perception.data import TorchDetectionDataset, collate, open_dataset
    from agrinav.perception.evaluate import evaluate_model

    from . import build_model

    if variants is None:
        variants = {
            "lightweight_ds focal (default)": ("lightweight_ds", {}),
            "lightweight_ds bce (spec loss)": ("lightweight_ds", {"cls_loss": "bce", "giou_weight": 0.0}),
            "lightweight_ds vfl": ("lightweight_ds", {"cls_loss": "vfl"}),
            "lightweight_ds focal, spec anchors": ("lightweight_ds", {"anchor_sizes": [[28, 56, 112]] * 3}),
        }
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    tr_ds, va_ds = open_dataset(train), open_dataset(val)
    tr = TorchDetectionDataset(tr_ds, size, train=True, augment=False)
    rows = []
    try:
        for label, (name, kw) in variants.items():
            torch.manual_seed(seed)
            m = build_model(name, input_size=size, **kw)
            opt = torch.optim.Adam(m.parameters(), lr=lr, weight_decay=1e-4)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
            g = torch.Generator().manual_seed(seed)
            loader = DataLoader(tr, batch_size=batch_size, shuffle=True, collate_fn=collate, generator=g,
                                drop_last=True)
            t0 = time.perf_counter()
            step, recent = 0, []
            m.train()
            while step < steps:
                for images, targets in loader:
                    losses = m.loss(m(images), targets)
                    opt.zero_grad()
                    losses["loss"].backward()
                    torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
                    opt.step()
                    sched.step()
                    recent = (recent + [float(losses["loss"].detach())])[-50:]
                    step += 1
                    if step >= steps:
                        break
            metrics, _ = evaluate_model(m, va_ds, size=size, batch_size=8)
            pc = metrics.get("per_class", {})
            rows.append({"variant": label, "model": name, "steps": steps,
                         "final_loss": statistics.fmean(recent), "AP50": metrics.get("AP50"),
                         "AP50_rice": (pc.get("rice") or {}).get("AP50"), "AP50_weed": (pc.get("weed") or {}).get("AP50"),
                         "seconds": time.perf_counter() - t0})
            log.info("%s: %s", label, rows[-1])
    finally:
        torch.set_num_threads(old)
    return rows
