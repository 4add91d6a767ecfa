"""Re-estimate the BatchNorm statistics of a trained detector's head, optionally one set per pyramid level.

A BatchNorm normalises a training batch by the batch's own mean and variance and keeps an exponential
moving average of them for evaluation. In a head shared across pyramid levels each level is its own
batch, so training normalises each level by its own statistics while the moving average blends
all levels: evaluation then normalises every level by the blend. :func:`calibrate_head_norms`
recomputes the statistics as a plain average over ``batches`` ("precise BN", Wu & Johnson 2021),
with :class:`~.layers.LevelBatchNorm` one per level, which is what the model was trained to see:

.. math::
    \\mu_l = \\frac{1}{K} \\sum_k \\bar{x}_{l,k}, \\qquad \\sigma^2_l = \\frac{1}{K} \\sum_k s^2_{l,k}

over the K batches, for level l (PyTorch's cumulative average with ``momentum=None``; :math:`s^2` is
the unbiased batch variance). Only the head's norms change; convs, backbone and FPN keep their weights.

Command (docs/MODELS.md, "Per-level BatchNorm in the head")::

    agrinav calibrate --model bundled --data synthetic:3:256 --level-norms --out runs/bundled_levelbn.pt
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from .layers import LevelBatchNorm

def head_batch_norms(model: nn.Module) -> list[nn.BatchNorm2d]:
    """Every ``nn.BatchNorm2d`` of ``model.head`` (per-level copies included)."""
    return [m for m in model.head.modules() if isinstance(m, nn.BatchNorm2d)]


def with_level_norms(model: nn.Module) -> nn.Module:
    """The same detector rebuilt with ``head_level_norms`` (every level's norm starting as the shared
    one's copy); ``model`` itself if it already has them."""
    from . import build_model

    if any(isinstance(m, LevelBatchNorm) for m in model.head.modules()):
        return model
    cfg = dict(model.config)
    cfg["head_level_norms"] = True
    new = build_model(model.name, **cfg)
    new.load_state_dict(model.state_dict())  # strict: each shared norm loads into every level's copy
    return new.eval()


@torch.no_grad()
def calibrate_head_norms(model: nn.Module, batches: Iterable[torch.Tensor]) -> int:
    """Recompute the running mean / variance of the head's BatchNorms as the average over ``batches``
    (normalised network inputs [B, 3, H, W]); everything else runs in eval mode and is unchanged.
    Returns the number of images seen; the model is left in eval mode."""
    norms = head_batch_norms(model)
    if not norms:
        raise ValueError(f"{model.name}: its head has no BatchNorm to calibrate")
    saved = [bn.momentum for bn in norms]
    model.eval()
    for bn in norms:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average
        bn.train()
    n = 0
    try:
        for x in batches:
            model(x)
            n += int(x.shape[0])
    finally:
        for bn, m in zip(norms, saved):
            bn.momentum = m
        model.eval()
    if n == 0:
        raise ValueError("no calibration images")
    return n


@torch.no_grad()
def level_statistics(model: nn.Module, batches: Iterable[torch.Tensor]) -> list[dict]:
    """How far each pyramid level's input to the head's first BatchNorm is from the statistics that
    normalise it in evaluation: [{"level", "variance_ratio", "mean_offset"}], where ``variance_ratio``
    is the channel mean of (the level's variance over ``batches``) / (the running variance used for that
    level) - 1.0 where they agree - and ``mean_offset`` the channel mean of |level mean - running mean|
    in units of the running standard deviation."""
    first = next(m for m in model.head.cls_tower.modules() if isinstance(m, (LevelBatchNorm, nn.BatchNorm2d)))
    seen: dict[int, list] = {}
    level = {"i": 0}

    def hook(mod, inp, out):
        x = inp[0]
        seen.setdefault(level["i"], []).append((x.mean((0, 2, 3)), x.var((0, 2, 3))))
        level["i"] += 1

    h = first.register_forward_hook(hook)
    model.eval()
    try:
        for x in batches:
            level["i"] = 0
            model(x)
    finally:
        h.remove()
    rows = []
    for i, stats in sorted(seen.items()):
        mean = torch.stack([m for m, _ in stats]).mean(0)
        var = torch.stack([v for _, v in stats]).mean(0)
        bn = first.norms[i] if isinstance(first, LevelBatchNorm) else first
        sd = bn.running_var.sqrt()
        rows.append({"level": i, "variance_ratio": float((var / bn.running_var).mean()),
                     "mean_offset": float(((mean - bn.running_mean).abs() / sd).mean())})
    return rows


def dataset_batches(specs: list[str], size, batch_size: int = 8, limit: int | None = None,
                    class_map: dict | None = None):
    """Normalised input batches of the images of ``specs`` (dataset specs), resized to ``size`` as in
    evaluation; at most ``limit`` images in all. ``class_map`` maps class names the readers do not know
    (the boxes go unused, but the readers refuse a name they cannot place)."""
    import numpy as np

    from agrinav.perception.data import open_dataset
    from agrinav.perception.detect import preprocess

    buf, seen = [], 0
    for spec in specs:
        ds = open_dataset(spec, class_map=class_map or None)
        for i in range(len(ds)):
            if limit is not None and seen >= limit:
                break
            img = ds.load_image(i)
            buf.append(preprocess(np.asarray(img), size))
            seen += 1
            if len(buf) == batch_size:
                yield torch.from_numpy(np.stack(buf))
                buf = []
    if buf:
        yield torch.from_numpy(np.stack(buf))


def calibrate_file(model: str, data: list[str], out: str, images: int | None = None, batch_size: int = 8,
                   level_norms: bool = False, class_map=None, loaded=None) -> tuple[str, int]:
    """Load ``model`` (a weights file or "bundled"; ``loaded``: its (model, meta) already loaded, e.g.
    from a training checkpoint by the CLI), optionally give it per-level head norms, re-estimate the
    head's statistics on the images of ``data`` (dataset specs, at most ``images``) and save it to
    ``out`` with the calibration recorded in its meta. Returns (out, images seen)."""
    from agrinav.config import check_out_folder
    from agrinav.perception.data import parse_class_map

    from . import ModelError, load_model, save_model

    class_map = parse_class_map(class_map, "--class-map")
    check_out_folder(out, "--out", file=True, what="the weights file")
    m, meta = loaded if loaded is not None else load_model(model)
    if not head_batch_norms(m):  # before reading any image
        raise ModelError(f"{model}: its head has no BatchNorm to calibrate (head_norm {m.config.get('head_norm')!r})")
    if level_norms:
        m = with_level_norms(m)
    size = meta.get("input_size") or m.config.get("input_size")
    n = calibrate_head_norms(m, dataset_batches(list(data), size, batch_size, images, class_map))
    meta = dict(meta)
    meta["head_norm_calibration"] = {"from": str(model), "data": list(data), "images": n,
                                     "level_norms": bool(level_norms)}
    save_model(m, out, meta)
    return str(out), n
