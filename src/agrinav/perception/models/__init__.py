"""Rice/weed detectors behind one interface (docs/MODELS.md; DETECTION contract).

``build_model(name, **kwargs)`` with name in ``MODEL_NAMES``:

* ``"weeddet"`` - Det-ResNet-50 + eFPN + ERetinaHead, VariFocal + SmoothL1 + GIoU (spec section WeedDet);
* ``"lightweight"`` - the spec's 5-stage CNN-FPN layout, class-weighted BCE + SmoothL1;
* ``"lightweight_ds"`` - the ~1.68 M-parameter depthwise-separable layout;
* ``"retinanet"`` - torchvision ``retinanet_resnet50_fpn`` (random init) wrapped.

Every model: ``forward(images) -> {"cls_logits" [B,N,C], "bbox_regression" [B,N,4], "anchors" [N,4],
"image_size" (H,W)}``, ``loss(outputs, targets) -> {"loss", ...}``, ``postprocess(outputs, ...) ->
[{"boxes", "scores", "labels"}]``, attributes ``name`` and ``config`` (``build_model(m.name, **m.config)``
rebuilds it). ``save_model`` / ``load_model`` write and read plain ``torch.save`` checkpoints
(state_dict + meta) that load with ``weights_only=True``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from agrinav.labels import CLASS_NAMES
from agrinav.weights import BUNDLED_MODELS

from .anchors import AnchorGenerator, AnchorParams, anchor_coverage
from .box_coder import BoxCoder, BoxCoderParams
from .detector import DenseDetector, DenseDetectorParams, Detector
from .lightweight import LightweightParams
from .losses import DenseLossParams, varifocal_loss
from .matcher import AtssMatcher, Matcher, MatcherParams, make_matcher
from .postprocess import postprocess_detections
from .retinanet import RetinaNetParams
from .weeddet import WeedDetParams

log = logging.getLogger("agrinav.perception.models")

MODEL_NAMES = ("weeddet", "lightweight", "lightweight_ds", "retinanet")
CHECKPOINT_FORMAT = "agrinav.detector/1"
BUNDLED_PATH = Path(__file__).resolve().parents[2] / "weights" / "bundled.pt"


def bundled_file(name: str) -> Path:
    """The weights file of a bundled model name (:data:`BUNDLED_MODELS`), beside :data:`BUNDLED_PATH`."""
    return BUNDLED_PATH.parent / BUNDLED_MODELS[name]


class ModelError(RuntimeError):
    """A checkpoint that cannot be loaded (missing, corrupt, wrong format)."""


class BrokenWeightsError(ModelError):
    """A well-formed checkpoint whose weights hold NaN or Inf values."""


def build_model(name: str, **kwargs) -> Detector:
    """A fresh (randomly initialised) detector; kwargs override the preset's defaults (see the *Params)."""
    if name == "weeddet":
        from .weeddet import build_weeddet
        return build_weeddet(**kwargs)
    if name in ("lightweight", "lightweight_ds"):
        from .lightweight import build_lightweight
        return build_lightweight(name, **kwargs)
    if name == "retinanet":
        from .retinanet import RetinaNetBaseline
        return RetinaNetBaseline(**kwargs)
    raise ValueError(f"unknown model {name!r} (one of {', '.join(MODEL_NAMES)})")


def _imagenet_stats() -> tuple[list[float], list[float]]:
    try:
        from agrinav.perception.data import IMAGENET_MEAN, IMAGENET_STD
        return [float(x) for x in IMAGENET_MEAN], [float(x) for x in IMAGENET_STD]
    except Exception:  # data layer not importable: the standard constants
        return [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]


def _plain(value: Any, key: str = "meta") -> Any:
    """Convert meta to types ``torch.load(weights_only=True)`` accepts; raise TypeError naming the key."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {(k if isinstance(k, (str, int)) else str(k)): _plain(v, f"{key}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _plain(value.tolist(), key)
    raise TypeError(f"{key}: cannot store a {type(value).__name__} in checkpoint meta (use plain types)")


def save_model(model: Detector, path: str | Path, meta: dict | None = None) -> Path:
    """Write {"format", "name", "config", "state_dict", "meta"} with ``torch.save``.

    ``meta`` gets defaults for input_size (from the config), class_names and normalisation if absent.
    """
    meta = dict(meta or {})
    mean, std = _imagenet_stats()
    meta.setdefault("input_size", model.config.get("input_size"))
    meta.setdefault("class_names", dict(CLASS_NAMES))
    meta.setdefault("normalisation", {"mean": mean, "std": std, "scale": "0-1 then (x - mean) / std, RGB"})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "name": model.name, "config": _plain(model.config, "config"),
                "state_dict": state, "meta": _plain(meta)}, path)
    return path


def check_finite(state_dict: dict, source) -> None:
    """ModelError naming ``source`` and the first tensor holding NaN or Inf: such weights give NaN scores,
    which every threshold drops, so a broken model would report "no rice, no weed" instead of failing."""
    for k, v in state_dict.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise BrokenWeightsError(f"{source}: weights {k!r} hold NaN or Inf values (a diverged or damaged run)")


def load_model(path: str | Path = "bundled", map_location: str | torch.device = "cpu") -> tuple[Detector, dict]:
    """(model in eval mode, meta) from a checkpoint path or a bundled model's name (:data:`BUNDLED_MODELS`:
    ``"bundled"`` is src/agrinav/weights/bundled.pt)."""
    if str(path) in BUNDLED_MODELS:
        p = bundled_file(str(path))
        if not p.is_file():
            raise ModelError(f"bundled detector weights not found at {p}: train a model and save it there "
                             f"(the training command writes it), or pass a checkpoint path instead of {str(path)!r}")
    else:
        p = Path(path)
        if p.is_dir():
            raise ModelError(f"{p}: a folder, not a weights file: give the file, e.g. {p / 'model.pt'} for a run's "
                             f"final weights")
        if not p.is_file():
            raise ModelError(f"{p}: no such checkpoint file (the bundled models are named "
                             f"{', '.join(sorted(BUNDLED_MODELS))})")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # corrupt, truncated, or not made by save_model
        import re

        first = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip().splitlines()[0] if str(e).strip() else ""
        hint = ("; a training checkpoint (last.pt)? give its run's model.pt"
                if "weights only load failed" in first.lower() else "")
        raise ModelError(f"{p}: cannot read checkpoint ({type(e).__name__}: {first[:200]}){hint}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "name" not in ckpt:
        raise ModelError(f"{p}: not an AgriNav detector checkpoint (expected keys format, name, config, "
                         "state_dict, meta)")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        log.warning("%s: checkpoint format %r, expected %r", p, ckpt.get("format"), CHECKPOINT_FORMAT)
    check_finite(ckpt["state_dict"], p)
    model = build_model(ckpt["name"], **(ckpt.get("config") or {}))
    missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
    if missing or unexpected:
        raise ModelError(f"{p}: weights do not fit model {ckpt['name']!r} (missing {list(missing)[:5]}, "
                         f"unexpected {list(unexpected)[:5]})")
    model.eval()
    return model, dict(ckpt.get("meta") or {})


def parameter_table(models=MODEL_NAMES) -> list[dict]:
    """Parameter counts per model and component; names or (label, name, kwargs) (see :mod:`.benchmark`)."""
    from .benchmark import parameter_table as _pt
    return _pt(models)


def latency_table(sizes=(512,), models=("weeddet", "lightweight", "lightweight_ds", "retinanet"), n=10,
                  threads: int = 2, channels_last: bool = False) -> list[dict]:
    """CPU latency per model and input size (see :mod:`.benchmark`)."""
    from .benchmark import latency_table as _lt
    return _lt(sizes, models, n, threads, channels_last=channels_last)


__all__ = ["MODEL_NAMES", "CLASS_NAMES", "BUNDLED_PATH", "BUNDLED_MODELS", "bundled_file", "ModelError", "build_model",
           "save_model", "load_model", "check_finite", "BrokenWeightsError",
           "parameter_table", "latency_table", "Detector", "DenseDetector", "DenseDetectorParams", "WeedDetParams",
           "LightweightParams", "RetinaNetParams", "AnchorGenerator", "AnchorParams", "anchor_coverage", "BoxCoder",
           "BoxCoderParams", "Matcher", "AtssMatcher", "MatcherParams", "make_matcher", "DenseLossParams", "varifocal_loss",
           "postprocess_detections"]
