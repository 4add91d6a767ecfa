"""Detector training: recipes as typed configs, resumable runs, per-epoch logs and plots.

One run lives in one ``out`` directory::

    out/
      config.yaml        the resolved TrainConfig (after --set overrides)
      last.pt            atomic checkpoint: model + optimizer + scheduler + epoch + RNG states + history
      best.pt            best model so far (``agrinav.perception.models.save_model`` format, loadable by eval/export)
      model.pt           final model (same format; = best.pt when ``select`` picks the best epoch)
      model_trained.pt   with ema.decay > 0: the last epoch's trained weights without the average
      train_log.csv      one row per epoch: lr, train loss (+ components), val loss, val AP50 / AP, time
      train_curves.png   train / val loss and val mAP per epoch
      skipped.json       samples skipped with --skip-bad (file and reason)
      data_report.json   per dataset (data.train[k], data.val[k]: its spec), what the reader dropped, clipped or excluded, and why
                         (DropReport: degenerate boxes, images without a valid box, unmatched files, ...)
      summary.json       what the run did (epochs, best epoch, stop reason, final metrics)

Resume exactness. Every epoch starts by re-seeding Python's, NumPy's and torch's global generators
from ``(seed, epoch)`` and draws its (oversampled) index order from a generator seeded the same way,
so the batches, augmentations and dropout of epoch *e* do not depend on what ran before. Together with
the model / optimizer / scheduler states in ``last.pt`` (written at the end of every epoch with
``tmp + os.replace``) a run killed at any point and restarted with ``--resume`` produces bit-identical
weights to an uninterrupted run on the same CPU (``tests/test_train.py`` kills a subprocess to check).

Learning-rate schedules are stepped once per iteration (so cosine schedules are smooth within an epoch):

- ``cosine``:           lr(t) = min_lr + (lr0 - min_lr) (1 + cos(pi t / T)) / 2,  T = epochs x iters/epoch
- ``cosine_restarts``:  the same within each cycle of ``restart_epochs`` (x ``restart_mult`` per cycle)
  (SGDR, ``torch.optim.lr_scheduler.CosineAnnealingWarmRestarts``)
- ``step``:             lr = lr0 x gamma^(number of ``step_epochs`` milestones passed)
- ``constant``:         lr = lr0
optionally preceded by ``warmup_iters`` of linear warm-up from ``warmup_factor x lr0``.

Weight averaging (``ema.decay = d > 0``, as torchvision's reference ``--model-ema``): after every optimizer
step the average is updated, theta_avg <- d theta_avg + (1 - d) theta, for the buffers (BatchNorm
statistics) as well as the parameters (``torch.optim.swa_utils.AveragedModel`` with
``get_ema_multi_avg_fn``). Its first update copies the model; what that copy held fades by d^t (0.998^2000 =
1.8 %). Validation, ``best.pt`` and ``model.pt`` use the average; ``last.pt`` holds the trained weights
and the average, so a resumed run continues both.

Knowledge distillation (``distill.teacher`` set): a frozen teacher detector on the same anchors scores
each training batch as the student sees it (its flip-TTA average with ``distill.tta``), and
``models/distill.py``'s terms join the loss, ``loss + weight (distill_cls + box_weight distill_box)``;
validation loss stays the ground-truth loss.

Early stopping ("stop when validation loss diverges from training loss"): after every epoch the
validation loss is compared with its best so far; when it has not improved by ``min_delta`` for
``patience`` consecutive epochs the run stops (``patience = 0`` disables it).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agrinav import config as cfglib
from agrinav.config import ConfigError, check
from agrinav.labels import CLASS_NAMES
from agrinav.progress import bar
from agrinav.perception.detect import TTA_MODES, size_hw
from agrinav.perception.thresholds import NMS_IOU, SCORE_THRESHOLDS

log = logging.getLogger("agrinav.perception.train")

MODEL_NAMES = ("weeddet", "lightweight", "lightweight_ds", "retinanet")


class TrainInputError(ValueError):
    """Bad training input (a corrupt image, a bad annotation, an empty dataset); the message names the file."""


# --------------------------------------------------------------------------------------------- config


MIN_TRAIN_SIZE = 64  # px; at 32 the coarsest level is 1 x 1, where BatchNorm cannot train on a batch of one


def _size_ok(size) -> bool:
    lo, hi = MIN_TRAIN_SIZE, 4096
    if isinstance(size, int):
        return lo <= size <= hi
    return isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and lo <= v <= hi for v in size)


def plain_size(size):
    """Config size -> int (square) or [h, w] list (as stored in weights meta and model configs)."""
    if isinstance(size, (list, tuple)):
        h, w = int(size[0]), int(size[1])
        return h if h == w else [h, w]
    return int(size)


@dataclass
class ModelParams:
    name: str = "lightweight"  # build_model name: weeddet | lightweight | lightweight_ds | retinanet
    input_size: int | list[int] = 192  # px, network input on CPU: S (square) or [h, w]; images are resized to it
    input_size_gpu: int | list[int] | None = None  # px, network input when training on CUDA (None = input_size)
    options: dict = field(default_factory=dict)  # extra build_model keyword arguments (architecture knobs)
    init: str | None = None  # path or "bundled" / "bundled-accurate": start from these weights; None = random

    def validate(self) -> None:
        check(self.name in MODEL_NAMES, "name", f"unknown model {self.name!r} (known: {', '.join(MODEL_NAMES)})")
        check(_size_ok(self.input_size), "input_size",
              f"must be S or [h, w] with sides in {MIN_TRAIN_SIZE}..4096 px (smaller: a 1 x 1 coarsest level)")
        check(self.input_size_gpu is None or _size_ok(self.input_size_gpu), "input_size_gpu",
              f"must be S or [h, w] with sides in {MIN_TRAIN_SIZE}..4096 px (smaller: a 1 x 1 coarsest level)")
        check(isinstance(self.options, dict) and all(isinstance(k, str) for k in self.options), "options",
              f"expected a mapping of build_model options, got {self.options!r}"[:200])


@dataclass
class DataParams:
    train: list[str] = field(default_factory=lambda: ["synthetic:0:200"])  # dataset specs, concatenated
    train_weights: list[float] = field(default_factory=list)  # sampling weight per train spec (empty = all 1)
    val: list[str] = field(default_factory=list)  # validation specs; empty = split val_fraction off each train set
    val_fraction: float = 0.1  # fraction of each training set held out for validation when val is empty
    # what that held-out split keeps together: none (each image alone), near-duplicates (frames whose
    # perceptual hashes are within data.check.MAX_DISTANCE bits, and chains of them: a video's frames, so
    # that validation does not score frames the model trained on a twin of), folder (the images of one
    # folder: one field, one day)
    val_group: str = "none"
    weed_oversample: float = 5.0  # sampling weight of weed-containing images (1 = no oversampling)
    augment: bool = True  # training augmentation of the data layer (flip, shift, brightness, blur, CLAHE ...)
    augment_params: dict = field(default_factory=dict)  # AugmentParams overrides, e.g. {hue: 0.0, blur_p: 0.1}
    num_workers: int = 0  # DataLoader worker processes (0 = load in the training process)
    preflight: bool = True  # decode every image and check every box before the first epoch
    cache_max_side: int = 0  # keep file images decoded in memory, downscaled to this longest side, px (0 = off)
    # difficult boxes (VOC <difficult>, COCO iscrowd, the synthetic generator's edge / hidden plants) in the
    # loss: false (default) trains them as ordinary boxes - the rice veto must see a rice plant that only
    # reaches into the frame too; true ignores their anchors (the VOC habit). Validation ignores them either way.
    ignore_difficult: bool = False
    # class names of VOC / COCO files -> rice | weed | ignore, for names the defaults do not know (DATASETS.md,
    # "Class names"), e.g. {Oryza sativa: rice, Echinochloa crus-galli: weed, stone: ignore}; every data.* set
    class_map: dict = field(default_factory=dict)

    def validate(self) -> None:
        check(len(self.train) > 0, "train", "give at least one training dataset spec")
        from agrinav.perception.data.sample import DatasetError, parse_class_map

        check(isinstance(self.class_map, dict), "class_map",
              f"must be a mapping {{NAME: rice|weed|ignore}}, got {self.class_map!r}"[:200])
        try:
            parse_class_map(self.class_map, source="")
        except DatasetError as e:
            raise ConfigError("class_map", e.problem) from None
        check(not self.train_weights or len(self.train_weights) == len(self.train), "train_weights",
              "give one weight per train spec (or none)")
        check(all(0 < w < math.inf for w in self.train_weights), "train_weights", "weights must be finite and > 0")
        if self.augment_params:
            from agrinav.perception.data.augment import AugmentParams

            known = {f.name for f in dataclasses.fields(AugmentParams)}
            check(isinstance(self.augment_params, dict), "augment_params",
                  f"expected a mapping of AugmentParams fields, got {self.augment_params!r}"[:200])
            bad = sorted(set(self.augment_params) - known, key=str)
            check(not bad, f"augment_params.{bad[0]}" if bad else "augment_params",
                  f"unknown augmentation parameter (known: {', '.join(sorted(known))})")
            try:
                ap = cfglib.from_dict(AugmentParams, self.augment_params)  # types as well as ranges
            except ConfigError as e:
                raise ConfigError(f"augment_params.{e.key}", e.message) from None
            # the converted values ("1e-2", which YAML 1.1 reads as a string, becomes 0.01)
            self.augment_params = {k: getattr(ap, k) for k in self.augment_params}
        check(0.0 <= self.val_fraction < 1.0, "val_fraction", "must be in [0, 1)")
        check(self.val_group in ("none", "near-duplicates", "folder"), "val_group",
              f"must be none, near-duplicates or folder, got {self.val_group!r}")
        check(1.0 <= self.weed_oversample < math.inf, "weed_oversample", "must be finite and >= 1 (1 = off)")
        check(self.num_workers >= 0, "num_workers", "must be >= 0")
        check(self.cache_max_side == 0 or self.cache_max_side >= 32, "cache_max_side", "must be 0 (off) or >= 32 px")


@dataclass
class OptimParams:
    name: str = "adam"  # sgd | adam | adamw
    lr: float = 5e-4  # initial learning rate
    momentum: float = 0.9  # SGD momentum (Adam: beta1)
    weight_decay: float = 1e-4  # L2 weight decay
    clip_norm: float = 1.0  # max gradient L2 norm (0 = no clipping)

    def validate(self) -> None:
        check(self.name in ("sgd", "adam", "adamw"), "name", "must be sgd, adam or adamw")
        check(0 < self.lr < math.inf, "lr", "must be finite and > 0")
        check(0.0 <= self.momentum < 1.0, "momentum", "must be in [0, 1)")
        check(0 <= self.weight_decay < math.inf, "weight_decay", "must be finite and >= 0")
        check(0 <= self.clip_norm < math.inf, "clip_norm", "must be finite and >= 0 (0 = off)")


@dataclass
class ScheduleParams:
    name: str = "cosine"  # cosine | cosine_restarts | step | constant
    step_epochs: list[int] = field(default_factory=lambda: [9])  # step: epochs after which lr *= gamma
    gamma: float = 0.1  # step: multiplicative factor
    restart_epochs: int = 4  # cosine_restarts: length of the first cycle, epochs (T_0)
    restart_mult: int = 1  # cosine_restarts: cycle length multiplier (T_mult)
    min_lr: float = 0.0  # floor of the cosine schedules
    warmup_iters: int = 0  # iterations of linear warm-up (0 = none)
    warmup_factor: float = 0.001  # warm-up starts at this fraction of lr

    def validate(self) -> None:
        check(self.name in ("cosine", "cosine_restarts", "step", "constant"), "name",
              "must be cosine, cosine_restarts, step or constant")
        check(all(e > 0 for e in self.step_epochs), "step_epochs", "epochs must be > 0")
        check(0 < self.gamma <= 1, "gamma", "must be in (0, 1]")
        check(self.restart_epochs >= 1, "restart_epochs", "must be >= 1")
        check(self.restart_mult >= 1, "restart_mult", "must be >= 1")
        check(0 <= self.min_lr < math.inf, "min_lr", "must be finite and >= 0")
        check(self.warmup_iters >= 0, "warmup_iters", "must be >= 0")
        check(0 < self.warmup_factor <= 1, "warmup_factor", "must be in (0, 1]")


@dataclass
class EmaParams:
    decay: float = 0.0  # per-step decay of an exponential moving average of the weights (0 = off; e.g. 0.998)

    def validate(self) -> None:
        check(self.decay == 0.0 or 0.0 < self.decay < 1.0, "decay", "must be 0 (off) or in (0, 1)")


@dataclass
class DistillParams:
    """Knowledge distillation from a teacher detector (``models/distill.py`` has the loss; DETECTION.md)."""

    teacher: str | None = None  # path, bundled or bundled-accurate: the teacher's weights (None = off)
    weight: float = 1.0  # 1; lambda, the distillation terms' weight beside the ground-truth loss
    box_weight: float = 1.0  # 1; mu, the box term's weight within the distillation
    gamma: float = 2.0  # 1; exponent of |p - q| in the classification term (0: plain soft BCE)
    box_min_score: float = 0.1  # 1; the box term only where the teacher's best class score reaches this
    tta: str = "none"  # none | hflip | flips: the teacher's flip TTA (2 or 4 teacher passes a step)

    def validate(self) -> None:
        check(self.teacher is None or (isinstance(self.teacher, str) and self.teacher.strip() != ""), "teacher",
              "must be a weights path, bundled or bundled-accurate (or null: off)")
        for k in ("weight", "box_weight", "gamma"):
            v = getattr(self, k)
            check(isinstance(v, (int, float)) and 0 <= v < math.inf, k, "must be finite and >= 0")
        # |p - q|^gamma has an infinite slope at p = q for 0 < gamma < 1: NaN gradients wherever they agree
        check(self.gamma == 0 or self.gamma >= 1, "gamma", "must be 0 or >= 1 (between, its gradient is NaN "
                                                            "where student and teacher agree)")
        check(0.0 <= self.box_min_score <= 1.0, "box_min_score", "must be a score in [0, 1]")
        check(self.tta in TTA_MODES, "tta", f"must be one of {', '.join(TTA_MODES)}")


@dataclass
class EarlyStopParams:
    patience: int = 3  # epochs without a val-loss improvement before stopping (0 = never stop early)
    min_delta: float = 0.0  # improvement smaller than this does not count (loss units)

    def validate(self) -> None:
        check(self.patience >= 0, "patience", "must be >= 0")
        check(0 <= self.min_delta < math.inf, "min_delta", "must be finite and >= 0")


@dataclass
class EvalParams:
    every: int = 1  # compute val loss and val mAP every N epochs (and always after the last)
    map: bool = True  # compute val mAP (COCOeval) as well as val loss
    score_threshold: float = 0.01  # detections kept for mAP (low: the PR curve needs the tail)
    max_detections: int = 100  # per image, for mAP
    select: str = "val_map50"  # which epoch becomes best.pt / model.pt: val_map50 | val_loss | last

    def validate(self) -> None:
        check(self.every >= 1, "every", "must be >= 1")
        check(0 <= self.score_threshold < 1, "score_threshold", "must be in [0, 1)")
        check(self.max_detections >= 1, "max_detections", "must be >= 1")
        check(self.select in ("val_map50", "val_loss", "last"), "select", "must be val_map50, val_loss or last")


@dataclass
class TrainConfig:
    recipe: str = "lightweight"  # a name for the recipe, stored with the weights
    model: ModelParams = field(default_factory=ModelParams)
    data: DataParams = field(default_factory=DataParams)
    optim: OptimParams = field(default_factory=OptimParams)
    schedule: ScheduleParams = field(default_factory=ScheduleParams)
    ema: EmaParams = field(default_factory=EmaParams)
    distill: DistillParams = field(default_factory=DistillParams)
    early_stop: EarlyStopParams = field(default_factory=EarlyStopParams)
    eval: EvalParams = field(default_factory=EvalParams)
    epochs: int = 12  # training epochs (one epoch = len(train set) oversampled draws)
    batch_size: int = 4  # images per step on CPU
    batch_size_gpu: int | None = None  # images per step on CUDA (None = batch_size)
    seed: int = 0  # seeds init, sampling and augmentation
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 0  # torch / OpenCV CPU threads (0 = leave the defaults; 1 is fastest on a shared 2-core CPU)
    max_iters_per_epoch: int = 0  # cap on steps per epoch (0 = a full epoch); for smoke tests
    channels_last: bool = True  # NHWC memory format for model and batches (convs ~1.4x faster on CPU, docs/MODEL_CARD.md)
    progress: bool = True  # tqdm progress bars on stderr

    def validate(self) -> None:
        check(self.epochs >= 1, "epochs", "must be >= 1")
        check(self.batch_size >= 1, "batch_size", "must be >= 1")
        check(self.batch_size_gpu is None or self.batch_size_gpu >= 1, "batch_size_gpu", "must be >= 1")
        check(self.device in ("auto", "cpu", "cuda"), "device", "must be auto, cpu or cuda")
        check(self.threads >= 0, "threads", "must be >= 0")
        check(self.max_iters_per_epoch >= 0, "max_iters_per_epoch", "must be >= 0")
        check(self.schedule.name not in ("cosine", "cosine_restarts") or self.schedule.min_lr <= self.optim.lr,
              "schedule.min_lr", f"{self.schedule.min_lr:g} is above optim.lr {self.optim.lr:g}: the learning rate "
                                 f"would rise during the run")


# Keys of a recipe that describe its own training data: when an override replaces ``data.train``, the
# recipe's values of these no longer fit it and are dropped unless the overrides set them too.
_TIED_TO_TRAIN = ("val", "train_weights")


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Load a :class:`TrainConfig` from YAML plus ``key=value`` overrides (ConfigError names the key).

    A recipe's ``data.val`` and ``data.train_weights`` belong to its ``data.train``. When an override
    sets ``data.train`` (your own dataset) and not them, they are dropped: validation then holds out
    ``data.val_fraction`` of your training data, and every training set is drawn with weight 1, instead of
    choosing the best epoch on the recipe's synthetic images.
    """
    overrides = list(overrides)
    data = cfglib.load_yaml(path) if path else {}
    keys = {o.split("=", 1)[0].strip() for o in overrides}
    recipe_data = data.get("data") if isinstance(data, dict) else None
    if "data.train" in keys and isinstance(recipe_data, dict):
        for k in _TIED_TO_TRAIN:
            if f"data.{k}" not in keys and recipe_data.get(k):
                log.info("data.train is overridden: dropping the recipe's data.%s (%s); set data.%s too to keep one",
                         k, recipe_data[k], k)
                del recipe_data[k]
    cfglib.apply_overrides(data, overrides)
    return cfglib.from_dict(TrainConfig, data)


SHIPPED_CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def shipped_configs() -> list[str]:
    """Names of the shipped training recipes (``train_*.yaml`` in ``agrinav/configs``)."""
    return sorted(f.stem for f in SHIPPED_CONFIG_DIR.glob("train_*.yaml"))


def shipped_config(name: str) -> Path:
    """Path of a shipped recipe (``train_weeddet``, ``train_baseline``, ``train_lightweight``, ``train_bundled``)."""
    p = SHIPPED_CONFIG_DIR / (name if name.endswith(".yaml") else f"{name}.yaml")
    if not p.is_file():
        raise ConfigError("", f"{p}: no such shipped config")
    return p


# ------------------------------------------------------------------------------------------ data


@dataclass
class PreparedData:
    train_sets: list  # list[DetectionDataset]
    val_sets: list  # list[DetectionDataset]
    skipped: list[dict]  # {"file": ..., "reason": ...}
    train_weights: list[float] = field(default_factory=list)  # sampling weight per train set
    reports: dict[str, dict] = field(default_factory=dict)  # "data.train[k]" -> {"spec", "counts", "entries"}


def _dataset_error_types() -> tuple:
    from agrinav.perception import data as dl

    return (getattr(dl, "DatasetError", TrainInputError), TrainInputError)


def _sample_file(ds, i: int) -> str:
    s = ds.samples[i]
    return s.source or f"{ds.name}#{s.image_id}"  # a file of a zip/tar as the user knows it (Sample.source)


def check_sample(ds, i: int, decode: bool = True) -> str | None:
    """Problem with sample ``i`` of ``ds`` (one line) or None: image decodes, sizes agree, boxes valid."""
    s = ds.samples[i]
    try:
        if decode:
            img = ds.load_image(i)
            if img is None or img.ndim != 3 or img.shape[2] != 3:
                return f"image is not an HxWx3 RGB array (got shape {getattr(img, 'shape', None)})"
            h, w = img.shape[:2]
            if (int(s.width), int(s.height)) != (w, h):
                return f"annotation says {s.width}x{s.height} px but the image is {w}x{h} px"
    except _dataset_error_types() as e:
        # the caller names the sample's file: do not say it twice
        return e.problem if getattr(e, "file", None) == _sample_file(ds, i) else str(e)
    except Exception as e:  # a decoder failure the data layer did not wrap
        return f"cannot read image: {type(e).__name__}: {e}"
    boxes = np.asarray(s.boxes, dtype=np.float64).reshape(-1, 4) if len(s.boxes) else np.zeros((0, 4))
    labels = np.asarray(s.labels).reshape(-1)
    if len(boxes) != len(labels):
        return f"{len(boxes)} boxes but {len(labels)} labels"
    bad = [int(v) for v in labels if int(v) not in CLASS_NAMES]
    if bad:
        return f"unknown class label {bad[0]} (known: 1 = rice, 2 = weed)"
    if len(boxes):
        if not np.isfinite(boxes).all():
            return "a box has a non-finite coordinate"
        tol = 1.0
        W, H = float(s.width), float(s.height)
        out = (boxes[:, 0] < -tol) | (boxes[:, 1] < -tol) | (boxes[:, 2] > W + tol) | (boxes[:, 3] > H + tol)
        if out.any():
            b = boxes[np.argmax(out)]
            return f"box [{b[0]:.1f}, {b[1]:.1f}, {b[2]:.1f}, {b[3]:.1f}] lies outside the {W:.0f}x{H:.0f} px image"
        degenerate = (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])
        if degenerate.any():
            b = boxes[np.argmax(degenerate)]
            return f"box [{b[0]:.1f}, {b[1]:.1f}, {b[2]:.1f}, {b[3]:.1f}] has x2 <= x1 or y2 <= y1"
    return None


def _skip_entry(x) -> dict:
    """The data layer's skipped entry ((file, reason) tuple, dict or str) -> {"file", "reason"}."""
    if isinstance(x, dict):
        return {"file": str(x.get("file", "")), "reason": str(x.get("reason", x.get("problem", "")))}
    if isinstance(x, (list, tuple)) and len(x) >= 2:
        return {"file": str(x[0]), "reason": str(x[1])}
    return {"file": str(x), "reason": "skipped by the data layer"}


def open_checked(spec: str, skip_bad: bool, preflight: bool = True, role: str = "train",
                 keep_empty: bool = False, class_map: dict | None = None,
                 progress: bool = False) -> tuple[Any, list[dict]]:
    """``open_dataset(spec)`` plus a preflight check of every sample.

    Without ``skip_bad`` the first problem raises :class:`TrainInputError` naming the file; with it bad
    samples are dropped and returned as ``[{"file", "reason"}]``. An empty result is always an error.
    ``keep_empty`` keeps images without a valid box (evaluation: their detections are false positives);
    training excludes them, as the spec does. What the reader dropped and why is ``ds.report``.
    ``class_map``: ``{name: rice|weed|ignore}`` for class names the defaults do not know. ``progress``:
    bars on stderr while a synthetic set renders and while the preflight decodes every image.
    """
    from agrinav.perception import data as dl

    try:
        ds = dl.open_dataset(spec, skip_bad=skip_bad, class_map=dl.parse_class_map(class_map) or None,
                             params=dl.ReadParams(keep_empty=True) if keep_empty else None, progress=progress)
    except _dataset_error_types() as e:
        raise TrainInputError(f"{role} dataset {spec!r}: {e}") from None
    skipped = [_skip_entry(x) for x in (getattr(ds, "skipped", None) or [])]
    if len(ds) == 0:
        raise TrainInputError(f"{role} dataset {spec!r} holds no images" + (
            f" ({len(skipped)} skipped as bad)" if skipped else ""))
    if preflight:
        keep = []
        for i in bar(range(len(ds)), f"checking {spec}", progress):
            problem = check_sample(ds, i, decode=True)
            if problem is None:
                keep.append(i)
                continue
            f = _sample_file(ds, i)
            if not skip_bad:
                raise TrainInputError(f"{role} dataset {spec!r}: {f}: {problem}")
            log.warning("skipping %s: %s", f, problem)
            skipped.append({"file": f, "reason": problem})
        if len(keep) < len(ds):
            if not keep:
                raise TrainInputError(f"{role} dataset {spec!r}: every image is bad ({len(skipped)} skipped)")
            ds = ds.subset(keep)
    return ds, skipped


def _scaled_meta(meta: dict | None, sx: float, sy: float) -> dict:
    """A sample's meta after resizing its image by (sx, sy): pixel points (per box, the synthetic crop-row
    lines) scaled too; a tile keeps its photo and where it lies in it, but not its window in the file (its
    pixels are now in memory, rescaled)."""
    out = {**dict(meta or {}), "cache_scale": [sx, sy]}
    if isinstance(out.get("box_base_px"), list):
        out["box_base_px"] = [[float(u) * sx, float(v) * sy] for u, v in out["box_base_px"]]
    if isinstance(out.get("rows_px"), list):
        out["rows_px"] = [[[float(u) * sx, float(v) * sy] for u, v in line] for line in out["rows_px"]]
    if isinstance(out.get("tile"), dict):  # where it lies in its photo stays (the photo's pixels)
        out["tile"] = {k: v for k, v in out["tile"].items() if k in ("of", "cut", "photo_size")}
    return out


def cache_images(ds, max_side: int, progress: bool = False, desc: str | None = None):
    """In-memory copy of ``ds`` with file images decoded once and downscaled (INTER_AREA) to at most
    ``max_side`` px on the longer side; boxes scale with them (x' = x * w'/w, y' = y * h'/h).

    Decoding a 1296 x 966 PNG on every draw costs more than a training step of a small model on this
    CPU; the augmentation / resize of the data layer then runs on the cached copy. ``progress`` shows a
    bar named ``desc`` on stderr (long for thousands of large files; synthetic sets, rendered when opened,
    are only copied here).
    """
    import cv2

    from agrinav.perception import data as dl

    out = []
    for i, s in enumerate(bar(ds.samples, desc or f"caching {getattr(ds, 'name', 'images')}", progress)):
        img = ds.load_image(i)
        h, w = img.shape[:2]
        f = min(1.0, float(max_side) / max(h, w))
        if f < 1.0:
            nw, nh = max(1, int(round(w * f))), max(1, int(round(h * f)))
            img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
        else:
            nw, nh = w, h
        sx, sy = nw / w, nh / h
        boxes = np.asarray(s.boxes, np.float32).reshape(-1, 4) * np.array([sx, sy, sx, sy], np.float32)
        out.append(dl.Sample(image_id=s.image_id, path=s.path, image=np.ascontiguousarray(img), width=nw, height=nh,
                             boxes=boxes, labels=np.asarray(s.labels).copy(), difficult=s.difficult.copy(),
                             meta=_scaled_meta(s.meta, sx, sy)))
    return dl.DetectionDataset(out, name=ds.name, class_names=getattr(ds, "class_names", None),
                               skipped=getattr(ds, "skipped", None), report=getattr(ds, "report", None))


def expand_spec(spec: str, key: str = "data") -> str:
    """Expand ``$VAR`` / ``${VAR}`` in a dataset spec; ConfigError naming ``key`` if a variable is unset."""
    import re

    for var in re.findall(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)\}?", spec):
        if var not in os.environ:
            raise ConfigError(key, f"{spec!r} uses ${var}, which is not set in the environment")
    return os.path.expandvars(spec)


def prepare_data(cfg: TrainConfig, skip_bad: bool = False) -> PreparedData:
    """Open the train / val datasets of ``cfg`` (splitting val off train when no val spec is given, keeping
    the groups of ``data.val_group`` on one side)."""
    from collections import Counter

    from agrinav.perception import data as dl
    from agrinav.perception.data.splits import image_groups

    train_sets, val_sets, skipped, reports = [], [], [], {}
    split_off = not cfg.data.val and cfg.data.val_fraction > 0
    for k, spec in enumerate(cfg.data.train):
        # images without a box are read too when validation is split off: validation keeps them (its
        # detections there are false positives, as in agrinav eval); training drops them below
        ds, sk = open_checked(expand_spec(spec, f"data.train[{k}]"), skip_bad, cfg.data.preflight, "train",
                              class_map=cfg.data.class_map, keep_empty=split_off, progress=cfg.progress)
        skipped += sk
        if cfg.data.cache_max_side:
            ds = cache_images(ds, cfg.data.cache_max_side, cfg.progress, f"caching data.train[{k}]")
        tr, va = ds, None
        if split_off and len(ds) >= 2:
            vf = cfg.data.val_fraction
            groups = image_groups(ds, cfg.data.val_group, progress=cfg.progress)
            parts = dl.split_dataset(ds, fractions=(1.0 - vf, vf, 0.0), seed=cfg.seed, groups=groups)
            if groups is not None:
                log.info("data.train[%d]: validation split with data.val_group %s: %d groups of several images, "
                         "each kept on one side", k, cfg.data.val_group,
                         sum(1 for n in Counter(groups).values() if n > 1))
            if len(parts[0]) and len(parts[1]):
                tr, va = parts[0], parts[1]
            elif groups is not None:
                log.warning("data.train[%d]: with data.val_group %s its %d images form too few groups to hold out "
                            "%g of them: no validation images from it (give data.val, or a finer grouping)",
                            k, cfg.data.val_group, len(ds), vf)
        if split_off:
            tr = _without_empty_images(tr, spec)
        train_sets.append(tr)
        if va is not None:
            val_sets.append(va)
        reports[f"data.train[{k}]"] = {"spec": spec, **ds.report.to_dict()}
    for k, spec in enumerate(cfg.data.val):
        ds, sk = open_checked(expand_spec(spec, f"data.val[{k}]"), skip_bad, cfg.data.preflight, "val",
                              class_map=cfg.data.class_map, keep_empty=True, progress=cfg.progress)
        skipped += sk
        reports[f"data.val[{k}]"] = {"spec": spec, **ds.report.to_dict()}
        if cfg.data.cache_max_side:
            ds = cache_images(ds, cfg.data.cache_max_side, cfg.progress, f"caching data.val[{k}]")
        val_sets.append(ds)
    if not cfg.data.ignore_difficult:  # train difficult boxes as ordinary ones (train and val share no sample)
        for ds in train_sets:
            for s in ds.samples:
                s.difficult = np.zeros(len(s.labels), bool)
    return PreparedData(train_sets, val_sets, skipped, list(cfg.data.train_weights), reports)


def _without_empty_images(ds, spec: str):
    """``ds`` less its images without a box (the spec excludes them from training), each one reported as
    ``no_valid_box`` in ``ds.report``; an error naming ``spec`` when none is left."""
    keep = [i for i, s in enumerate(ds.samples) if len(s.labels)]
    if len(keep) == len(ds):
        return ds
    for s in ds.samples:
        if not len(s.labels):
            ds.report.add(str(s.path or s.image_id), "no_valid_box", "image excluded from training")
    if not keep:
        raise TrainInputError(f"train dataset {spec!r}: no image with a valid box to train on")
    return ds.subset(keep, name=ds.name)


def sampling_weights(datasets: Sequence, weed_factor: float, seed: int,
                     dataset_weights: Sequence[float] | None = None) -> np.ndarray:
    """Per-image sampling probabilities of the concatenated ``datasets``: weed images get ``weed_factor``,
    and every image of dataset k is further multiplied by ``dataset_weights[k]`` (default 1).

    Uses the data layer's ``oversample_sampler`` (a WeightedRandomSampler, whose weights are read, or an
    index list, whose repeat counts become weights).
    """
    from agrinav.perception import data as dl

    out = []
    for ds in datasets:
        n = len(ds)
        if weed_factor <= 1.0:
            out.append(np.ones(n))
            continue
        sampler = dl.oversample_sampler(ds, weed_factor=weed_factor, seed=seed)
        w = getattr(sampler, "weights", None)
        if w is not None:
            w = np.asarray(w.detach().cpu().numpy() if hasattr(w, "detach") else w, dtype=np.float64)
        else:
            idx = np.asarray(list(sampler), dtype=np.int64)
            w = np.bincount(idx, minlength=n).astype(np.float64)
        if len(w) != n:
            raise RuntimeError(f"oversample_sampler returned {len(w)} weights for {n} images")
        out.append(w)
    if dataset_weights:
        out = [w * float(dataset_weights[k]) for k, w in enumerate(out)]
    w = np.concatenate(out) if out else np.zeros(0)
    return w / w.sum() if w.sum() > 0 else w


# ------------------------------------------------------------------------------------------ helpers


def resolve_device(name: str = "auto"):
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device", "CUDA was asked for but torch sees no CUDA device")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def epoch_seed(seed: int, epoch: int) -> int:
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 12_345) % (2**31 - 1)


def rng_states() -> dict:
    import torch

    st = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """A training checkpoint (``last.pt``) as :func:`train` writes it, read with ``weights_only=True``: no
    code in the file can run. Beyond torch's own safe types, only the numpy array and dtype types of the
    saved numpy RNG state are allowed."""
    import torch

    core = getattr(np, "_core", None) or np.core  # numpy 2 / numpy 1
    rebuild = core.multiarray._reconstruct
    # a file saved under the other numpy major version names the function by that version's module
    allowed = [rebuild, (rebuild, "numpy.core.multiarray._reconstruct"),
               (rebuild, "numpy._core.multiarray._reconstruct"), np.ndarray, np.dtype, type(np.dtype(np.uint32))]
    with torch.serialization.safe_globals(allowed):
        return torch.load(path, map_location=map_location, weights_only=True)


def set_rng_states(st: dict) -> None:
    import torch

    random.setstate(st["python"])
    np.random.set_state(st["numpy"])
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path.tmp`` then ``os.replace`` (a reader never sees a half-written file)."""
    import torch

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def make_optimizer(params, p: OptimParams):
    import torch

    params = [q for q in params if q.requires_grad]
    if p.name == "sgd":
        return torch.optim.SGD(params, lr=p.lr, momentum=p.momentum, weight_decay=p.weight_decay)
    if p.name == "adam":
        return torch.optim.Adam(params, lr=p.lr, betas=(p.momentum, 0.999), weight_decay=p.weight_decay)
    return torch.optim.AdamW(params, lr=p.lr, betas=(p.momentum, 0.999), weight_decay=p.weight_decay)


def make_scheduler(opt, p: ScheduleParams, epochs: int, iters_per_epoch: int):
    """Per-iteration LR scheduler for the recipe (see the module docstring for the formulas)."""
    from torch.optim import lr_scheduler as L

    total = max(1, epochs * iters_per_epoch)
    if p.name == "cosine":
        main = L.CosineAnnealingLR(opt, T_max=max(1, total - p.warmup_iters), eta_min=p.min_lr)
    elif p.name == "cosine_restarts":
        main = L.CosineAnnealingWarmRestarts(opt, T_0=max(1, p.restart_epochs * iters_per_epoch),
                                             T_mult=p.restart_mult, eta_min=p.min_lr)
    elif p.name == "step":
        main = L.MultiStepLR(opt, milestones=[max(0, e * iters_per_epoch - p.warmup_iters) for e in p.step_epochs],
                             gamma=p.gamma)
    else:
        main = L.ConstantLR(opt, factor=1.0, total_iters=0)
    if p.warmup_iters > 0:
        warm = L.LinearLR(opt, start_factor=p.warmup_factor, end_factor=1.0, total_iters=p.warmup_iters)
        return L.SequentialLR(opt, [warm, main], milestones=[p.warmup_iters])
    return main


def make_ema(model, decay: float):
    """An exponential moving average of ``model``'s parameters and buffers (None when ``decay`` is 0).

    theta_avg <- decay x theta_avg + (1 - decay) x theta after each ``update_parameters(model)``;
    ``.module`` is the averaged model (same class, so it saves, validates and exports like ``model``).
    """
    if not decay:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


class _TorchView:
    """Index a list of TorchDetectionDataset as one dataset; errors name the file (TrainInputError)."""

    def __init__(self, datasets: Sequence, torch_sets: Sequence):
        self.datasets = list(datasets)
        self.torch_sets = list(torch_sets)
        self.offsets = np.cumsum([0] + [len(d) for d in self.torch_sets])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, i: int) -> tuple[int, int]:
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return k, int(i - self.offsets[k])

    def __getitem__(self, i: int):
        k, j = self.locate(int(i))
        try:
            return self.torch_sets[k][j]
        except _dataset_error_types() as e:
            raise TrainInputError(str(e)) from None
        except Exception as e:
            raise TrainInputError(f"{_sample_file(self.datasets[k], j)}: cannot prepare sample: "
                                  f"{type(e).__name__}: {e}") from e


def _torch_sets(datasets, size, train: bool, augment: bool, augment_params: dict | None = None):
    from agrinav.perception import data as dl

    kw = {}
    if augment_params:
        from agrinav.perception.data.augment import AugmentParams

        kw["params"] = AugmentParams(**augment_params)
    return [dl.TorchDetectionDataset(d, size=size, train=train, augment=augment, **kw) for d in datasets]


def _targets_to(targets, device):
    out = []
    for t in targets:
        d = dict(t)
        for k in ("boxes", "labels"):
            if k in d and hasattr(d[k], "to"):
                d[k] = d[k].to(device)
        out.append(d)
    return out


def _loader(view, indices, batch_size, num_workers, shuffle_seed: int | None = None):
    import torch
    from torch.utils.data import DataLoader

    from agrinav.perception import data as dl

    collate = getattr(dl, "collate", None) or getattr(dl.TorchDetectionDataset, "collate")
    g = torch.Generator()
    g.manual_seed(0 if shuffle_seed is None else shuffle_seed)
    return DataLoader(view, batch_size=batch_size, sampler=list(int(i) for i in indices), collate_fn=collate,
                      num_workers=num_workers, generator=g,
                      worker_init_fn=(lambda wid: seed_everything((shuffle_seed or 0) + 1 + wid)) if num_workers else None)


def build_from_config(cfg: TrainConfig, input_size: int, init: bool = True):
    """Build the model of ``cfg`` (seeded), initialised from ``cfg.model.init`` if given and ``init`` (a
    resumed run takes its weights from the checkpoint instead)."""
    import torch

    from agrinav.perception import models

    seed_everything(cfg.seed)
    kwargs = dict(cfg.model.options)
    kwargs.setdefault("num_classes", 2)
    kwargs["input_size"] = plain_size(input_size)
    try:
        model = models.build_model(cfg.model.name, **kwargs)
    except ConfigError as e:  # a model option's own check: name it by its place in the config
        key = e.key if e.key.startswith("model.") else f"model.options.{e.key}"
        raise ConfigError(key, e.message) from None
    except (TypeError, ValueError) as e:  # a value of the wrong kind deep in the layers
        raise ConfigError("model.options", f"cannot build {cfg.model.name} from {cfg.model.options!r}"[:300]
                          + f" ({type(e).__name__}: {e})") from None
    if cfg.model.init and init:
        from agrinav.perception.models.layers import shared_norm_state

        try:
            src, _ = models.load_model(cfg.model.init)
        except models.ModelError as e:
            raise ConfigError("model.init", str(e)) from None
        state = shared_norm_state(src.state_dict(), model)
        try:
            missing, unexpected = model.load_state_dict(state, strict=False)
        except RuntimeError as e:  # same names, other shapes: another width or layout
            raise ConfigError("model.init", f"{cfg.model.init}: its weights do not fit {cfg.model.name} with these "
                                            f"options ({str(e).splitlines()[-1].strip()[:300]})") from None
        if 2 * len(unexpected) > len(state):  # a grown model loads all of its source; this is another one
            raise ConfigError("model.init", f"{cfg.model.init}: {len(unexpected)} of its {len(state)} weights have no "
                                            f"place in {cfg.model.name} (another architecture)")
        log.info("initialised from %s (%d missing, %d unexpected keys)", cfg.model.init, len(missing), len(unexpected))
        del src
    torch.manual_seed(cfg.seed)
    return model


def load_teacher(cfg: TrainConfig, student, input_size):
    """``(teacher, sha256 of its file)`` of ``cfg.distill`` (``(None, None)`` when off): frozen, and checked
    against ``student`` at ``input_size``: both dense detectors on the same anchors, box coding and
    classes, and mirrorable there if ``distill.tta`` is set (ConfigError naming the key otherwise). The
    global random state is left as it was."""
    if not cfg.distill.teacher:
        return None, None
    import hashlib

    import torch

    from agrinav.perception import models
    from agrinav.perception.models.detector import DenseDetector
    from agrinav.perception.models.distill import DistillError, check_compatible
    from agrinav.perception.models.tta import TTAError, tta_layout

    spec = cfg.distill.teacher
    if not isinstance(student, DenseDetector):
        raise ConfigError("model.name", f"distillation needs a dense student (weeddet, lightweight, lightweight_ds), "
                                        f"not {student.name}")
    with torch.random.fork_rng(devices=[]):  # building the teacher draws its (overwritten) random init
        try:
            teacher, _ = models.load_model(spec)
        except models.ModelError as e:
            raise ConfigError("distill.teacher", str(e)) from None
    if not isinstance(teacher, DenseDetector):
        raise ConfigError("distill.teacher", f"distillation needs a dense teacher (weeddet, lightweight, "
                                             f"lightweight_ds) on the student's anchors; {spec} is {teacher.name}")
    sw, tw = tuple(student.box_coder.params.weights), tuple(teacher.box_coder.params.weights)
    if sw != tw:
        raise ConfigError("distill.teacher", f"{spec}: the teacher encodes boxes with box_coder_weights {tw}, the "
                                             f"student with {sw}: their box deltas cannot be compared")
    teacher.eval()
    teacher.requires_grad_(False)
    h, w = size_hw(input_size)
    if cfg.distill.tta != "none":
        try:
            tta_layout(teacher, h, w)
        except TTAError as e:
            raise ConfigError("distill.tta", str(e)) from None
    was = student.training
    student.eval()
    try:
        with torch.no_grad():
            x = torch.zeros(1, 3, h, w)
            s_out = student(x)
            try:
                t_out = teacher(x)
            except (RuntimeError, ValueError) as e:
                raise ConfigError("distill.teacher", f"{spec}: the teacher fails on a {w} x {h} px input "
                                                     f"({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
            check_compatible(s_out, t_out)
    except DistillError as e:
        sa, ta = student.anchor_generator.params, teacher.anchor_generator.params
        layouts = ""
        if sa != ta:
            def layout(p):
                size = f"anchor_sizes {list(p.sizes)}" if p.sizes is not None else f"anchor_base_scale {p.base_scale:g}"
                return (f"strides {list(p.strides)}, {size}, anchor_ratios {list(p.ratios)}, anchor_center_offset "
                        f"{p.center_offset:g}")
            layouts = (f". The teacher's anchors: {layout(ta)}; the student's: {layout(sa)}. Give the student the "
                       f"teacher's in model.options (the strides come with the architecture)")
        raise ConfigError("distill.teacher", f"{spec}: {e}{layouts}") from None
    finally:
        student.train(was)
    path = models.bundled_file(spec) if spec in models.BUNDLED_MODELS else Path(spec)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    log.info("distilling from %s (%s, sha256 %s%s): weight %g, box weight %g", spec, teacher.name, digest[:12],
             f", teacher TTA {cfg.distill.tta}" if cfg.distill.tta != "none" else "", cfg.distill.weight,
             cfg.distill.box_weight)
    return teacher, digest


def teacher_outputs(teacher, images, tta: str = "none") -> dict:
    """The frozen teacher's raw outputs on a training batch (its flip-TTA average when ``tta`` is set)."""
    import torch

    from agrinav.perception.models.tta import flip_tta

    with torch.no_grad():
        return flip_tta(teacher, images, teacher, tta) if tta != "none" else teacher(images)


def with_distillation(losses: dict, outputs: dict, teacher_out: dict, student, p: DistillParams) -> dict:
    """``losses`` (the student's ground-truth loss) with the distillation terms added to ``loss``
    (``loss + weight (distill_cls + box_weight distill_box)``) and reported as ``distill_cls`` and
    ``distill_box`` (detached, like the other components)."""
    import torch

    from agrinav.perception.models.distill import distill_loss

    lp = student.loss_params
    kd = distill_loss(outputs, teacher_out, losses["num_pos"], p.gamma, p.box_min_score,
                      torch.tensor(lp.class_weights), lp.smooth_l1_beta)
    total = losses["loss"] + p.weight * (kd["distill_cls"] + p.box_weight * kd["distill_box"])
    return {**losses, "loss": total, "distill_cls": kd["distill_cls"].detach(),
            "distill_box": kd["distill_box"].detach()}


def weights_meta(cfg: TrainConfig, input_size: int, extra: dict | None = None) -> dict:
    from agrinav.perception import data as dl

    meta = {
        "input_size": plain_size(input_size),
        "class_names": dict(CLASS_NAMES),
        "normalisation": {"mean": [float(v) for v in dl.IMAGENET_MEAN], "std": [float(v) for v in dl.IMAGENET_STD],
                          "scale": "RGB uint8 / 255, then (x - mean) / std"},
        "score_thresholds": {str(k): v for k, v in SCORE_THRESHOLDS.items()},
        "nms_iou": NMS_IOU,
        "recipe": cfg.recipe,
        "training": cfglib.to_dict(cfg),
    }
    if extra:
        meta.update(extra)
    return meta


# ------------------------------------------------------------------------------------------ loop


def _to_device(images, device, channels_last: bool):
    """A batch on ``device``, in NHWC memory order when ``channels_last``."""
    import torch

    return images.to(device, memory_format=torch.channels_last if channels_last else torch.contiguous_format)


def _epoch_loss(model, view, indices, batch_size, device, num_workers, channels_last: bool = False,
                progress: bool = False) -> dict[str, float]:
    """Mean loss components over ``indices`` with the model in eval mode (no gradient)."""
    import torch

    model.eval()
    sums: dict[str, float] = {}
    n = 0
    batches = _loader(view, indices, batch_size, num_workers)
    with torch.no_grad():
        for images, targets in bar(batches, "val loss", progress):
            out = model(_to_device(images, device, channels_last))
            losses = model.loss(out, _targets_to(targets, device))
            b = images.shape[0]
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v) * b
            n += b
    return {k: v / max(1, n) for k, v in sums.items()}


def _plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(ep, [h["train_loss"] for h in history], "o-", label="train loss")
    vl = [(h["epoch"], h["val_loss"]) for h in history if h.get("val_loss") is not None]
    if vl:
        ax[0].plot(*zip(*vl), "s-", label="val loss")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("loss")
    ax[0].legend()
    ax[0].grid(alpha=0.3)
    vm = [(h["epoch"], h["val_ap50"]) for h in history if h.get("val_ap50") is not None]
    if vm:
        ax[1].plot(*zip(*vm), "o-", label="val AP50 (COCO)")
    va = [(h["epoch"], h["val_ap"]) for h in history if h.get("val_ap") is not None]
    if va:
        ax[1].plot(*zip(*va), "s-", label="val AP@[.5:.95]")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("mAP")
    ax[1].set_ylim(0, 1)
    if vm or va:
        ax[1].legend()
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _write_csv(history: list[dict], path: Path) -> None:
    keys: list[str] = []
    for h in history:
        for k in h:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for h in history:
        w.writerow({k: ("" if h.get(k) is None else h[k]) for k in keys})
    atomic_write_text(path, buf.getvalue())


def train(cfg: TrainConfig, out_dir: str | Path, resume: bool = False, device: str | None = None,
          skip_bad: bool = False, stop_after_epoch: int | None = None) -> dict:
    """Train ``cfg`` into ``out_dir``; returns the run summary (also written to summary.json).

    ``resume`` continues from ``out_dir/last.pt`` exactly where it stopped. ``stop_after_epoch`` ends
    the run (as if interrupted) after that many completed epochs. Raises :class:`TrainInputError` for
    bad data and :class:`ConfigError` for a bad config, before any training step.
    """
    import torch

    out = cfglib.check_out_folder(out_dir)
    ckpt_path = out / "last.pt"
    if resume and not ckpt_path.is_file():
        raise TrainInputError(f"{ckpt_path}: nothing to resume (no checkpoint in {out})")
    if not resume and ckpt_path.is_file():
        raise TrainInputError(f"{out} already holds a run ({ckpt_path}); pass --resume to continue it "
                              f"or choose another --out")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
        try:
            import cv2

            cv2.setNumThreads(cfg.threads)
        except Exception:  # cv2 is optional here
            pass
    try:
        with _run_lock(out):
            return _train(cfg, out, ckpt_path, resume, device, skip_bad, stop_after_epoch)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):  # refused before it wrote anything: no empty folder
            out.rmdir()
        raise
    finally:
        torch.set_num_threads(threads_before)


RUN_LOCK = ".agrinav-train.lock"  # in a run folder while a process trains into it (its pid and host)


@contextlib.contextmanager
def _run_lock(out: Path):
    """Hold ``out/.agrinav-train.lock`` while training: a second ``agrinav train`` (or ``--resume``) into the
    same folder is refused while the first runs, instead of both writing last.pt and train_log.csv. A lock
    whose process is gone (killed) is taken over with a warning."""
    import socket

    lock = out / RUN_LOCK
    me = f"{os.getpid()} {socket.gethostname()}"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid_s, _, host = lock.read_text().strip().partition(" ")
                pid = int(pid_s)
            except (OSError, ValueError):
                pid, host = -1, ""
            alive = host == socket.gethostname() and pid > 0 and _pid_alive(pid)
            if alive or (host and host != socket.gethostname()):
                raise TrainInputError(f"{out}: another agrinav train (pid {pid} on {host or 'this machine'}) is "
                                      f"writing to this folder ({lock}); wait for it to end, or remove the lock "
                                      f"if that process is gone") from None
            log.warning("%s: taking over the lock of process %s, which is gone (a killed run)", lock, pid_s or "?")
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me + "\n")
        break
    try:
        yield lock
    finally:
        try:
            if lock.read_text().strip() == me:
                lock.unlink()
        except OSError:
            pass


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


# Config keys that cannot change on resume: the optimizer's state holds lr, momentum and weight decay, the
# scheduler's its length and the keys its schedule reads (they would be overridden without a word); the
# epochs before the resume were selected by eval.select and averaged by ema.decay (a change would compare
# one metric with another, or mix averaged and plain weights).
_RESTORED_ON_RESUME = ("epochs", "optim.lr", "optim.momentum", "optim.weight_decay", "eval.select", "ema.decay",
                       "distill.weight", "distill.box_weight", "distill.gamma", "distill.box_min_score", "distill.tta")
_SCHEDULE_KEYS = {"cosine": ("min_lr",), "cosine_restarts": ("restart_epochs", "restart_mult", "min_lr"),
                  "step": ("step_epochs", "gamma"), "constant": ()}
_WARMUP_KEYS = ("warmup_iters", "warmup_factor")


def _init_hint(out: Path) -> str:
    """``--set model.init=...``: the weights of the run in ``out`` to train on from in a new run."""
    weights = next((f for f in (out / "model.pt", out / "best.pt") if f.is_file()), None)
    return f"--set model.init={weights if weights else str(out / 'best.pt') + ', once an epoch has ended'}"


def _with_defaults(saved: dict, defaults: dict) -> dict:
    """``saved`` with the keys it lacks taken from ``defaults`` (recursively)."""
    out = dict(saved)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(out[k], dict) and isinstance(v, dict):
            out[k] = _with_defaults(out[k], v)
    return out


def _changed_keys(saved: dict, now: dict, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two config dicts (sorted)."""
    out = []
    for k in sorted(set(saved) | set(now), key=str):
        a, b, key = saved.get(k), now.get(k), f"{prefix}{k}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changed_keys(a, b, key + ".")
        elif a != b:
            out.append(key)
    return out


def _restored_diffs(saved: dict, now: dict) -> list[str]:
    """'key (old -> new)' for each key that cannot change on resume (:data:`_RESTORED_ON_RESUME` and the
    keys the run's schedule reads) that differs between the checkpoint's config and the config it is
    resumed with. A key the checkpoint's config lacks (an older version's) is not compared."""
    sched = (saved.get("schedule") or {}).get("name")
    warm = _WARMUP_KEYS if (saved.get("schedule") or {}).get("warmup_iters") else ()  # off: its factor is unused
    keys = list(_RESTORED_ON_RESUME) + [f"schedule.{k}" for k in _SCHEDULE_KEYS.get(sched, ()) + warm]
    out = []
    for key in keys:
        head, _, leaf = key.partition(".")
        a, b = saved.get(head), now.get(head)
        if leaf:
            if leaf not in (a or {}):
                continue
            a, b = (a or {}).get(leaf), (b or {}).get(leaf)
        if a != b:
            out.append(f"{key} ({a!r} -> {b!r})")
    return out


def _train(cfg: TrainConfig, out: Path, ckpt_path: Path, resume: bool, device: str | None, skip_bad: bool,
           stop_after_epoch: int | None) -> dict:
    import torch

    from agrinav.perception import models
    from agrinav.perception.evaluate import evaluate_model

    dev = resolve_device(device or cfg.device)
    on_gpu = dev.type == "cuda"
    size = plain_size((cfg.model.input_size_gpu or cfg.model.input_size) if on_gpu else cfg.model.input_size)
    tsize = size if isinstance(size, int) else tuple(size)
    batch = (cfg.batch_size_gpu or cfg.batch_size) if on_gpu else cfg.batch_size

    # the model first: a bad model option or init is named before minutes of reading data
    model = build_from_config(cfg, size, init=not resume)
    teacher, teacher_sha = load_teacher(cfg, model, size)  # as the model: a teacher that cannot teach it is named first
    prepared = prepare_data(cfg, skip_bad=skip_bad or False)
    seed_everything(cfg.seed)  # the random state the model left, whatever reading the data drew
    if prepared.skipped:
        atomic_write_text(out / "skipped.json", json.dumps(prepared.skipped, indent=2))
        log.warning("skipped %d bad samples (listed in %s)", len(prepared.skipped), out / "skipped.json")
    if any(r["counts"] for r in prepared.reports.values()):
        atomic_write_text(out / "data_report.json", json.dumps(prepared.reports, indent=2))
        for key, r in prepared.reports.items():
            if r["counts"]:
                log.info("%s %s: %s (listed in %s)", key, r["spec"],
                         ", ".join(f"{k}={v}" for k, v in sorted(r["counts"].items())), out / "data_report.json")
    train_view = _TorchView(prepared.train_sets, _torch_sets(prepared.train_sets, tsize, True, cfg.data.augment,
                                                             cfg.data.augment_params))
    val_view = _TorchView(prepared.val_sets, _torch_sets(prepared.val_sets, tsize, False, False)) if prepared.val_sets else None
    weights = sampling_weights(prepared.train_sets, cfg.data.weed_oversample, cfg.seed, prepared.train_weights)
    n_train = len(train_view)
    iters = math.ceil(n_train / batch)
    if cfg.max_iters_per_epoch:
        iters = min(iters, cfg.max_iters_per_epoch)
    draws = min(n_train, iters * batch)

    model = model.to(dev)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    if teacher is not None:
        teacher = teacher.to(dev)
        if cfg.channels_last:
            teacher = teacher.to(memory_format=torch.channels_last)
    opt = make_optimizer(model.parameters(), cfg.optim)
    sched = make_scheduler(opt, cfg.schedule, cfg.epochs, iters)
    ema = make_ema(model, cfg.ema.decay)
    evaluated = ema.module if ema is not None else model  # what validation sees and what is saved
    history: list[dict] = []
    start_epoch = 0
    best = {"epoch": None, "value": None, "metric": cfg.eval.select}
    es = {"best_val_loss": None, "bad_epochs": 0}
    stop_reason = None
    cfg_dict = cfglib.to_dict(cfg)
    if resume:
        try:
            ck = load_checkpoint(ckpt_path, map_location=dev)
        except Exception as e:  # truncated, foreign, or a pickle that would run code
            raise TrainInputError(f"--resume: {ckpt_path}: cannot read the checkpoint "
                                  f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
        need = ("model", "optimizer", "scheduler", "epoch", "rng", "config")
        lacking = [k for k in need if not isinstance(ck, dict) or k not in ck]
        if lacking or not isinstance(ck["config"], dict):
            raise TrainInputError(f"--resume: {ckpt_path}: not a training checkpoint (it lacks "
                                  f"{', '.join(lacking) or 'a config'}; a weights file such as model.pt cannot be "
                                  f"resumed)")
        # a key the checkpoint lacks came later (ema, distill): its run had the default, which is what it did
        diff = _changed_keys(_with_defaults(ck["config"], cfglib.to_dict(TrainConfig())), cfg_dict)
        saved_sha = ck.get("teacher_sha256")
        saved_teacher = (ck["config"].get("distill") or {}).get("teacher")
        if saved_teacher and not cfg.distill.teacher:  # the rest of the run would learn from the labels alone
            raise TrainInputError(f"--resume: {ckpt_path}: the run was taught by distill.teacher={saved_teacher}; "
                                  f"resume it with that teacher, or train on from its weights in a new run "
                                  f"({_init_hint(out)})")
        if cfg.distill.teacher and not saved_teacher:
            raise TrainInputError(f"--resume: {ckpt_path}: the run was trained without a teacher; resume it without "
                                  f"distill.teacher, or teach its weights in a new run ({_init_hint(out)})")
        if saved_sha and teacher_sha and saved_sha != teacher_sha:
            raise TrainInputError(f"--resume: {ckpt_path}: the run was taught by a teacher file with sha256 "
                                  f"{saved_sha[:12]}..., but distill.teacher {cfg.distill.teacher} now holds "
                                  f"{teacher_sha[:12]}...: resume with the same teacher file, or train on from the "
                                  f"run's weights in a new run ({_init_hint(out)})")
        was = (ck["config"].get("optim") or {}).get("name")
        if was != cfg.optim.name:
            raise TrainInputError(f"--resume: {ckpt_path} was trained with optim.name={was}; resume it with that "
                                  f"optimizer, not {cfg.optim.name}")
        sch = ck["config"].get("schedule") or {}
        shape = (sch.get("name"), (sch.get("warmup_iters") or 0) > 0)
        if shape != (cfg.schedule.name, cfg.schedule.warmup_iters > 0):  # the saved state would load, wrongly
            raise TrainInputError(f"--resume: {ckpt_path} was trained with schedule.name={shape[0]} "
                                  f"{'with' if shape[1] else 'without'} warm-up; resume it with that schedule")
        fixed = _restored_diffs(ck["config"], cfg_dict)
        saved_iters = ck.get("iters_per_epoch")
        if saved_iters is not None and saved_iters != iters:
            fixed.append(f"steps per epoch ({saved_iters} -> {iters}: the data, max_iters_per_epoch or the batch, "
                         f"which is {batch} here on {dev.type} from "
                         f"{'batch_size_gpu' if on_gpu and cfg.batch_size_gpu else 'batch_size'})")
        saved_size = ck.get("input_size")
        if saved_size is not None and plain_size(saved_size) != plain_size(size):
            fixed.append(f"input size ({saved_size} -> {size}: model.input_size{'_gpu' if on_gpu else ''})")
        if fixed:  # the checkpoint's optimizer and schedule states would silently override these
            raise TrainInputError(f"--resume: {ckpt_path}: the learning-rate schedule, optimizer settings, steps, "
                                  f"epoch selection, weight average and distillation are saved with the run and "
                                  f"cannot change on resume, but this config changes {'; '.join(fixed)}. Resume with "
                                  f"the run's values, or train on from its weights in a new run ({_init_hint(out)})")
        if diff:  # what is left may change (data, augmentation, logging ...), but not without a word
            log.warning("resuming with a config that differs from the checkpoint's in %s; the result will not "
                        "equal an uninterrupted run", ", ".join(diff))
        try:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            sched.load_state_dict(ck["scheduler"])
        except (RuntimeError, KeyError, ValueError) as e:  # another model layout or schedule
            raise TrainInputError(f"--resume: {ckpt_path} does not fit this config (it differs in "
                                  f"{', '.join(diff) or 'nothing'}): {type(e).__name__}: "
                                  f"{str(e).splitlines()[-1].strip()[:300]}") from None
        if ema is not None:
            if ck.get("ema") is None:
                raise TrainInputError(f"{ckpt_path}: the run was trained without ema; resume it with ema.decay=0")
            ema.load_state_dict(ck["ema"])
        done = int(ck["epoch"]) >= int(ck["config"].get("epochs", cfg.epochs)) or ck.get("stop_reason")
        if done and (out / "model.pt").is_file():
            how = ck.get("stop_reason") or f"all {ck['epoch']} epochs ran"
            raise TrainInputError(f"--resume: {out} has finished ({how}; its model.pt is written): nothing to "
                                  f"resume. Train on from it in a new run: --set model.init={out / 'model.pt'}")
        kept = (ck.get("best") or {}).get("epoch")
        if kept is not None and cfg.eval.select != "last" and not (out / "best.pt").is_file():
            raise TrainInputError(f"--resume: {out / 'best.pt'} is missing: the run's best epoch so far ({kept}) "
                                  f"is kept only there; copy it beside {ckpt_path.name} from the run's folder (it "
                                  f"would become model.pt if no later epoch beats it)")
        start_epoch = int(ck["epoch"])
        history = list(ck.get("history", []))
        best = dict(ck.get("best", best))
        es = dict(ck.get("early_stop", es))
        stop_reason = ck.get("stop_reason")
        set_rng_states(ck["rng"])
        log.info("resuming %s at epoch %d/%d", out, start_epoch + 1, cfg.epochs)
    atomic_write_text(out / "config.yaml", _yaml_dump(cfg_dict))
    meta_base = {"train_sets": [d.name for d in prepared.train_sets], "val_sets": [d.name for d in prepared.val_sets],
                 "train_images": n_train, "device": str(dev)}
    if teacher_sha:
        meta_base["teacher_sha256"] = teacher_sha  # which file taught the weights, beside distill.teacher's path
    log.info("training %s (%s) on %s: %d train images (%d val), %d x %d px, batch %d, %d iters/epoch, %d epochs",
             cfg.recipe, cfg.model.name, dev, n_train, len(val_view) if val_view else 0, *size_hw(size)[::-1], batch,
             iters, cfg.epochs)

    epoch = start_epoch
    while epoch < cfg.epochs and stop_reason is None:
        t0 = time.time()
        es_seed = epoch_seed(cfg.seed, epoch)
        seed_everything(es_seed)
        g = torch.Generator()
        g.manual_seed(es_seed)
        idx = torch.multinomial(torch.as_tensor(weights, dtype=torch.double), draws, replacement=True, generator=g)
        model.train()
        sums: dict[str, float] = {}
        seen = 0
        nonfinite = 0
        # the project's bar (agrinav.progress): drawn once the epoch has run for a while, redrawn at most
        # every few seconds, cleared when done, so a log file gets no empty 0 % bar per epoch
        epoch_bar = bar(_loader(train_view, idx.tolist(), batch, cfg.data.num_workers, es_seed),
                        f"epoch {epoch + 1}/{cfg.epochs}", cfg.progress, total=iters, file=sys.stderr,
                        dynamic_ncols=True)
        for it, (images, targets) in enumerate(epoch_bar):
            if it >= iters:
                break
            x = _to_device(images, dev, cfg.channels_last)
            outputs = model(x)
            losses = model.loss(outputs, _targets_to(targets, dev))
            if teacher is not None:
                losses = with_distillation(losses, outputs, teacher_outputs(teacher, x, cfg.distill.tta), model,
                                           cfg.distill)
            loss = losses["loss"]
            opt.zero_grad(set_to_none=True)
            if not torch.isfinite(loss):
                nonfinite += 1
                log.warning("epoch %d iter %d: non-finite loss %s, step skipped", epoch + 1, it, float(loss))
                if nonfinite > max(3, iters // 4):
                    raise FloatingPointError(f"training diverged: {nonfinite} non-finite losses in epoch {epoch + 1}; "
                                             f"lower optim.lr or raise schedule.warmup_iters")
                sched.step()
                continue
            loss.backward()
            if cfg.optim.clip_norm > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip_norm)
            opt.step()
            sched.step()
            if ema is not None:
                ema.update_parameters(model)
            b = images.shape[0]
            seen += b
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) * b
            if cfg.progress:
                epoch_bar.set_postfix(loss=f"{sums['loss'] / max(1, seen):.4f}", lr=f"{opt.param_groups[0]['lr']:.2e}",
                                refresh=False)
        epoch_bar.close()
        row: dict[str, Any] = {"epoch": epoch + 1, "lr": opt.param_groups[0]["lr"],
                               "train_loss": sums.get("loss", float("nan")) / max(1, seen)}
        for k, v in sums.items():
            if k != "loss":
                row[f"train_{k}"] = v / max(1, seen)
        last = epoch + 1 == cfg.epochs  # not at stop_after_epoch: an interrupted run validates and selects as
        # an uninterrupted one does, so that resuming it gives the same best.pt / model.pt
        row["val_loss"] = row["val_ap50"] = row["val_ap"] = None
        if val_view is not None and ((epoch + 1) % cfg.eval.every == 0 or last):
            vl = _epoch_loss(evaluated, val_view, range(len(val_view)), batch, dev, cfg.data.num_workers,
                             cfg.channels_last, cfg.progress)
            row["val_loss"] = vl.get("loss")
            if cfg.eval.map:
                m, _ = evaluate_model(evaluated, prepared.val_sets, size=tsize, device=dev, batch_size=batch,
                                      score_threshold=cfg.eval.score_threshold,
                                      max_detections=cfg.eval.max_detections, progress=cfg.progress)
                row["val_ap50"] = m["AP50"]
                row["val_ap"] = m["AP"]
                row["val_weed_ap50"] = m["per_class"]["weed"]["AP50"]
                row["val_rice_ap50"] = m["per_class"]["rice"]["AP50"]
        row["time_s"] = round(time.time() - t0, 2)
        history.append(row)
        log.info("epoch %d/%d: train loss %.4f, val loss %s, val AP50 %s (%.1f s)", epoch + 1, cfg.epochs,
                 row["train_loss"], _fmt(row["val_loss"]), _fmt(row["val_ap50"]), row["time_s"])

        # best model
        metric = {"val_map50": row.get("val_ap50"), "val_loss": row.get("val_loss"), "last": epoch + 1}[cfg.eval.select]
        if metric is None and cfg.eval.select != "last":
            metric = None
        better = metric is not None and (best["value"] is None or (
            metric < best["value"] if cfg.eval.select == "val_loss" else metric >= best["value"]))
        # no metric yet (eval.map off, or no val epoch): the last epoch so far stands in, also after a resume
        if better or (best["value"] is None and last):
            best = {"epoch": epoch + 1, "value": metric, "metric": cfg.eval.select}
            models.save_model(evaluated, out / "best.pt", weights_meta(cfg, size, {**meta_base, "epoch": epoch + 1,
                                                                              "val": _val_summary(row)}))
        # early stop on diverging validation loss
        if cfg.early_stop.patience and row["val_loss"] is not None:
            vlv = float(row["val_loss"])
            if es["best_val_loss"] is None or vlv < es["best_val_loss"] - cfg.early_stop.min_delta:
                es = {"best_val_loss": vlv, "bad_epochs": 0}
            else:
                es["bad_epochs"] += 1
                if es["bad_epochs"] >= cfg.early_stop.patience:
                    by = f" by min_delta {cfg.early_stop.min_delta:g}" if cfg.early_stop.min_delta else ""
                    stop_reason = (f"early stop: val loss {vlv:.4f} has not improved on {es['best_val_loss']:.4f}{by} "
                                   f"for {es['bad_epochs']} epochs")
                    log.info(stop_reason)
        epoch += 1
        atomic_torch_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                           "ema": ema.state_dict() if ema is not None else None, "epoch": epoch,
                           "history": history, "best": best, "early_stop": es,
                           "stop_reason": stop_reason, "rng": rng_states(), "config": cfg_dict,
                           "model_name": cfg.model.name, "input_size": size, "iters_per_epoch": iters,
                           "teacher_sha256": teacher_sha}, ckpt_path)
        _write_csv(history, out / "train_log.csv")
        try:
            _plot(history, out / "train_curves.png")
        except Exception as e:  # a plot must never stop a run
            log.warning("could not draw train_curves.png: %s", e)
        if stop_after_epoch is not None and epoch >= stop_after_epoch and epoch < cfg.epochs:
            log.info("stopping after epoch %d as asked (resume with --resume)", epoch)
            return {"out": str(out), "epochs_done": epoch, "interrupted": True, "history": history}

    # final model
    finished = epoch >= cfg.epochs or stop_reason is not None
    if cfg.eval.select == "last" or best["epoch"] is None:
        models.save_model(evaluated, out / "model.pt", weights_meta(cfg, size, {**meta_base, "epoch": epoch,
                                                                           "val": _val_summary(history[-1] if history else {})}))
    else:
        import shutil

        shutil.copyfile(out / "best.pt", out / "model.pt")
    if ema is not None:  # the optimizer's own weights, to compare with the average (agrinav eval)
        models.save_model(model, out / "model_trained.pt", weights_meta(cfg, size, {**meta_base, "epoch": epoch,
                                                                                   "ema": "without"}))
    summary = {"out": str(out), "recipe": cfg.recipe, "model": cfg.model.name, "device": str(dev), "input_size": size,
               "epochs_done": epoch, "finished": finished, "stop_reason": stop_reason, "best": best,
               "skipped": len(prepared.skipped), "train_images": n_train,
               "dropped": {key: r["counts"] for key, r in prepared.reports.items()},
               "val_images": len(val_view) if val_view else 0, "history": history}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=_json_default))
    return summary


def _val_summary(row: dict) -> dict:
    return {k: row.get(k) for k in ("val_loss", "val_ap50", "val_ap", "val_weed_ap50", "val_rice_ap50") if k in row}


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def _yaml_dump(d: dict) -> str:
    import yaml

    return yaml.safe_dump(d, sort_keys=False)
