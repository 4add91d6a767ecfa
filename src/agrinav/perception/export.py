"""ONNX export (opset 17), an output check against PyTorch, INT8 quantisation and onnxruntime speed.

What is exported. The network's **raw head outputs**, not decoded boxes: the ONNX graph maps
``images`` float32 [B,3,S,S] (RGB, ``(v/255 - mean)/std`` with the ImageNet mean/std) to every tensor the
PyTorch ``forward`` returns, under the same names: ``cls_logits`` [B,N,2] (column 0 = rice = label 1,
column 1 = weed = label 2; apply a sigmoid for scores) and ``bbox_regression`` [B,N,4] (box deltas
relative to the anchors, decoded as in the model's ``postprocess``). The anchors [N,4] (xyxy, input
pixels) are a constant of the input size and do not go into the graph; export writes them next to it as
``<file>.anchors.npy`` for consumers outside AgriNav. Post-processing (sigmoid, per-class thresholds rice 0.25 / weed 0.15, box decoding, NMS at
IoU 0.45, top 100) stays outside the graph: it is the model's own ``postprocess``, which
``agrinav detect`` / ``agrinav eval`` apply to the onnxruntime outputs
(:func:`agrinav.perception.detect.load_onnx_detector`), so ONNX and PyTorch share one decoder. The
architecture name, build kwargs, input size, normalisation and thresholds are stored as JSON in the ONNX
``metadata_props["agrinav"]`` and in a ``<file>.json`` sidecar report.

Check. After export, onnxruntime and PyTorch run the same inputs (random images and synthetic paddy
images); the maximum absolute difference per output is reported and export fails
(:class:`ExportError`) above ``tolerance`` (default 1e-3 on logits / deltas).

INT8. ``onnxruntime.quantization``: static QDQ (per-channel int8 weights, uint8 activations, calibration
by MinMax over synthetic paddy images, Conv/MatMul/Gemm only so the anchor constant stays float) or
dynamic (int8 weights, activations quantised at run time). The accuracy loss is measured: COCO AP50 of the
float and the int8 model on a small synthetic set from an unseen seed, and both speeds.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from agrinav.labels import CLASS_NAMES
from agrinav.perception.detect import size_hw
from agrinav.perception.thresholds import NMS_IOU, SCORE_THRESHOLDS

log = logging.getLogger("agrinav.perception.export")

OPSET = 17
DEFAULT_CALIB = "synthetic:777:32"  # static INT8 calibration images
DEFAULT_EVAL_SET = "synthetic:4242:40"  # the fp32-vs-int8 AP50 check


class ExportError(RuntimeError):
    """Export failed or the exported model disagrees with PyTorch beyond the tolerance."""


def _wrapper(model, keys: list[str]):
    """Dict outputs -> tuple in a fixed key order (the ONNX exporter needs a tuple)."""
    import torch

    class Flat(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, images):
            out = self.m(images)
            return tuple(out[k] for k in keys)

    return Flat(model).eval()


def _plain(size):
    h, w = size_hw(size)
    return h if h == w else [h, w]


def tensor_output_keys(model, size) -> list[str]:
    """Forward outputs that go into the graph: batched tensors (the constant ``anchors`` stays outside)."""
    import torch

    with torch.no_grad():
        out = model.eval()(torch.zeros(1, 3, *size_hw(size)))
    return [k for k, v in out.items() if isinstance(v, torch.Tensor) and k != "anchors" and v.dim() >= 1]


def onnx_meta(model, meta: dict, size: int, keys: list[str]) -> dict:
    from agrinav.perception import data as dl

    cfg = dict(getattr(model, "config", {}) or {})
    cfg["input_size"] = _plain(size)
    return {"model_name": getattr(model, "name", meta.get("model_name")), "model_config": cfg,
            "input_size": _plain(size), "input": "images", "outputs": keys,
            "class_names": {str(k): v for k, v in (meta.get("class_names") or CLASS_NAMES).items()},
            "normalisation": {"mean": [float(v) for v in dl.IMAGENET_MEAN], "std": [float(v) for v in dl.IMAGENET_STD]},
            "score_thresholds": meta.get("score_thresholds", {str(k): v for k, v in SCORE_THRESHOLDS.items()}),
            "nms_iou": meta.get("nms_iou", NMS_IOU), "postprocess": "outside the graph (model.postprocess)"}


def export_onnx(model, path: str | Path, size: int, meta: dict | None = None, opset: int = OPSET) -> dict:
    """Export ``model`` (raw head outputs) to ``path``; returns the agrinav metadata written into it."""
    import onnx
    import torch

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ExportError(f"{path}: cannot create its folder ({e})") from None
    model = model.cpu().eval()
    keys = tensor_output_keys(model, size)
    x = torch.zeros(1, 3, *size_hw(size))
    with torch.no_grad():
        ref = model(x)
    dyn = {"images": {0: "batch"}, **{k: {0: "batch"} for k in keys}}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(_wrapper(model, keys), (x,), str(path), opset_version=opset, input_names=["images"],
                              output_names=keys, dynamic_axes=dyn, do_constant_folding=True, dynamo=False)
    except TypeError:  # an exporter without the legacy path
        torch.onnx.export(_wrapper(model, keys), (x,), str(path), opset_version=opset, input_names=["images"],
                          output_names=keys, dynamic_shapes=None)
    except Exception as e:
        raise ExportError(f"torch.onnx.export failed for {getattr(model, 'name', 'model')}: {e}") from e
    m = onnx_meta(model, meta or {}, size, keys)
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = "agrinav", json.dumps(m)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    if isinstance(ref.get("anchors"), torch.Tensor):
        np.save(anchors_path(path), ref["anchors"].detach().cpu().numpy().astype(np.float32))
    return m


def anchors_path(onnx_path: str | Path) -> Path:
    """``model.onnx`` -> ``model.anchors.npy``: the [N,4] xyxy anchors (input px) the deltas refer to."""
    p = Path(onnx_path)
    return p.with_name(p.stem + ".anchors.npy")


def _check_inputs(size: int, n_random: int = 2, n_synthetic: int = 2, seed: int = 0) -> list[np.ndarray]:
    """Inputs for the check: standard-normal noise and normalised synthetic paddy images."""
    from agrinav.perception.detect import preprocess

    rng = np.random.default_rng(seed)
    xs = [rng.standard_normal((1, 3, *size_hw(size))).astype(np.float32) for _ in range(n_random)]
    if n_synthetic:
        try:
            from agrinav.perception import data as dl

            ds = dl.open_dataset(f"synthetic:{9000 + seed}:{n_synthetic}")
            xs += [preprocess(ds.load_image(i), size)[None] for i in range(len(ds))]
        except Exception as e:  # the check still runs on noise
            log.warning("synthetic check images unavailable: %s", e)
    return xs


def check_onnx(model, path: str | Path, size: int, tolerance: float = 1e-3, threads: int = 0) -> dict:
    """Max |onnxruntime - PyTorch| per output over a few inputs; ExportError above ``tolerance``."""
    import onnxruntime as ort
    import torch

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    model = model.cpu().eval()
    diffs = {k: 0.0 for k in names}
    scale = {k: 0.0 for k in names}
    xs = _check_inputs(size)
    for x in xs:
        with torch.no_grad():
            ref = model(torch.from_numpy(x))
        got = sess.run(None, {"images": x})
        for k, g in zip(names, got):
            r = ref[k].detach().cpu().numpy()
            if r.shape != np.asarray(g).shape:
                raise ExportError(f"{path}: output {k} has shape {np.asarray(g).shape}, PyTorch gives {r.shape}")
            for who, v in (("PyTorch", r), ("onnxruntime", g)):
                if not np.isfinite(v).all():  # max() would skip a NaN difference and pass a broken model
                    raise ExportError(f"{path}: output {k} of {who} holds NaN or Inf values: the weights or the "
                                      f"graph are broken")
            diffs[k] = max(diffs[k], float(np.max(np.abs(r - g))) if r.size else 0.0)
            scale[k] = max(scale[k], float(np.max(np.abs(r))) if r.size else 0.0)
    worst = max(diffs.values()) if diffs else 0.0
    rep = {"max_abs_diff": worst, "max_abs_diff_per_output": diffs, "max_abs_value_per_output": scale,
           "tolerance": tolerance, "inputs": len(xs)}
    if worst > tolerance:
        raise ExportError(f"{path}: onnxruntime differs from PyTorch by {worst:.3g} (> tolerance {tolerance:g}) "
                          f"in {max(diffs, key=diffs.get)}")
    return rep


class _CalibReader:
    def __init__(self, arrays: list[np.ndarray]):
        self.arrays = list(arrays)
        self.i = 0

    def get_next(self):
        if self.i >= len(self.arrays):
            return None
        self.i += 1
        return {"images": self.arrays[self.i - 1]}

    def rewind(self):
        self.i = 0


def _dataset(spec_or_ds, class_map: dict | None = None):
    """A dataset spec opened, or an already opened DetectionDataset as it is."""
    from agrinav.perception import data as dl

    if isinstance(spec_or_ds, str):
        return dl.open_dataset(spec_or_ds, class_map=class_map or None)
    return spec_or_ds


def calibration_arrays(spec, size: int, class_map: dict | None = None) -> list[np.ndarray]:
    """Network inputs of every image of ``spec`` (a dataset spec or an opened dataset)."""
    from agrinav.perception.detect import preprocess

    ds = _dataset(spec, class_map)
    return [preprocess(ds.load_image(i), size)[None].astype(np.float32) for i in range(len(ds))]


def quantize_int8(src: str | Path, dst: str | Path, size: int, mode: str = "static",
                  calib=None, class_map: dict | None = None) -> dict:
    """INT8 copy of an exported model (``static`` QDQ with calibration on ``calib``, a dataset spec or an
    opened dataset, or ``dynamic``)."""
    import onnx
    from onnxruntime import quantization as q

    src, dst = Path(src), Path(dst)
    calib = calib or DEFAULT_CALIB
    tmp = dst.with_name(dst.stem + ".prep.onnx")
    try:
        q.shape_inference.quant_pre_process(str(src), str(tmp), skip_symbolic_shape=True)
        base = tmp
    except Exception as e:
        log.warning("quant_pre_process failed (%s); quantising the model as exported", e)
        base = src
    ops = ["Conv", "MatMul", "Gemm"]
    try:
        if mode == "static":
            reader = _CalibReader(calibration_arrays(calib, size, class_map))
            q.quantize_static(str(base), str(dst), reader, quant_format=q.QuantFormat.QDQ, per_channel=True,
                              activation_type=q.QuantType.QUInt8, weight_type=q.QuantType.QInt8,
                              op_types_to_quantize=ops, calibrate_method=q.CalibrationMethod.MinMax)
        elif mode == "dynamic":
            q.quantize_dynamic(str(base), str(dst), weight_type=q.QuantType.QInt8, op_types_to_quantize=ops)
        else:
            raise ExportError(f"unknown int8 mode {mode!r} (static or dynamic)")
    finally:
        if tmp.exists():
            tmp.unlink()
    # carry the agrinav metadata over
    meta = {p.key: p.value for p in onnx.load(str(src), load_external_data=False).metadata_props}
    proto = onnx.load(str(dst))
    del proto.metadata_props[:]
    for k, v in meta.items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(proto, str(dst))
    return {"mode": mode, "calibration": (calib if isinstance(calib, str) else getattr(calib, "name", None))
            if mode == "static" else None, "file": str(dst),
            "size_bytes": dst.stat().st_size}


def onnx_fps(path: str | Path, size: int = 512, threads: int = 2, runs: int = 50, warmup: int = 5,
             batch: int = 1) -> dict:
    """onnxruntime inference speed (raw outputs, no post-processing) on this CPU."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((batch, 3, *size_hw(size))).astype(np.float32)
    name = sess.get_inputs()[0].name
    for _ in range(warmup):
        sess.run(None, {name: x})
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        sess.run(None, {name: x})
        ts.append(time.perf_counter() - t)
    ts = np.asarray(ts)
    return {"fps": float(batch / ts.mean()), "ms_mean": float(ts.mean() * 1e3), "ms_p50": float(np.median(ts) * 1e3),
            "ms_p90": float(np.percentile(ts, 90) * 1e3), "threads": threads, "runs": runs, "input": [batch, 3, *size_hw(size)]}


def ap50_of(model_spec: str, dataset_spec, size: int | None = None, class_map: dict | None = None) -> dict:
    """COCO AP / AP50 of a model spec (.pt, bundled or .onnx) on a dataset spec or an opened dataset (score
    threshold 0.01)."""
    from agrinav.perception.detect import load_detector
    from agrinav.perception.evaluate import evaluate_model

    det = load_detector(model_spec)
    ds = _dataset(dataset_spec, class_map)
    m, _ = evaluate_model(det.model, [ds], size=size or det.input_size, predictor=det.batch_predictor(0.01, 100))
    return {"AP": m["AP"], "AP50": m["AP50"], "rice_AP50": m["per_class"]["rice"]["AP50"],
            "weed_AP50": m["per_class"]["weed"]["AP50"]}


def _checked_out(out: Path) -> Path:
    """``--out`` refused up front unless it can be written as an .onnx file."""
    from agrinav.config import ConfigError, check_out_folder

    if out.suffix.lower() != ".onnx":
        raise ConfigError("--out", f"{out}: must end in .onnx (the INT8 copy, the anchors and the report are "
                                   f"named after it)")
    check_out_folder(out, "--out", file=True, what="the .onnx file")
    report = Path(str(out) + ".json")
    if report.is_dir():
        raise ConfigError("--out", f"{out}: its report {report} is a directory")
    return out


def _open_option(option: str, spec: str, class_map: dict | None, skip_bad: bool = False):
    """The dataset of a ``--calib`` / ``--eval-set`` value, opened and every image decoded before anything
    is exported (so a truncated file cannot stop the command with the fp32 file half-reported); an error
    naming the option. ``skip_bad``: bad files are left out and listed in the log instead."""
    from agrinav.config import ConfigError
    from agrinav.perception import data as dl
    from agrinav.perception.data import DatasetError

    try:
        ds = dl.open_dataset(spec, class_map=class_map or None, skip_bad=skip_bad).decoded(skip_bad=skip_bad)
    except DatasetError as e:
        raise ConfigError(option, str(e)) from None
    if not len(ds):
        raise ConfigError(option, f"{spec}: holds no images")
    return ds


def run_export(model_spec: str, out: str | Path | None = None, fmt: str = "onnx", int8: bool = False,
               int8_mode: str = "static", size: int | None = None, tolerance: float = 1e-3, opset: int = OPSET,
               calib: str | None = None, eval_set: str | None = None, fps_runs: int = 30,
               threads: int = 2, class_map=None, skip_bad: bool = False) -> dict:
    """The ``export`` command: ONNX file + check (+ INT8 copy with its accuracy loss); report in ``<out>.json``.

    ``calib`` (static INT8 only; None: ``DEFAULT_CALIB``) and ``eval_set`` (INT8 only; None:
    ``DEFAULT_EVAL_SET``, "" skips the check) are opened before the export, and refused where they would
    have no effect. ``class_map`` (``{name: value}`` or ``["NAME=rice|weed|ignore"]``) and ``skip_bad``
    (leave bad files of those sets out instead of stopping) apply to both.
    A previous report beside ``out`` is removed first, so that a failed check leaves no passing report."""
    import math

    from agrinav.config import ConfigError
    from agrinav.perception.data import parse_class_map
    from agrinav.perception.detect import load_detector
    from agrinav.perception.models import BUNDLED_MODELS

    class_map = parse_class_map(class_map, "--class-map")

    if fmt != "onnx":
        raise ExportError(f"unknown export format {fmt!r} (only onnx)")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise ConfigError("--tolerance", f"must be a finite number >= 0, got {tolerance}")
    if calib is not None and not (int8 and int8_mode == "static"):
        raise ConfigError("--calib", "applies only to --int8 with --int8-mode static")
    if calib == "":
        raise ConfigError("--calib", "empty dataset spec (static INT8 needs calibration images)")
    if eval_set is not None and not int8:
        raise ConfigError("--eval-set", "applies only to --int8")
    calib_ds = (_open_option("--calib", calib or DEFAULT_CALIB, class_map, skip_bad)
                if int8 and int8_mode == "static" else None)
    eval_set = DEFAULT_EVAL_SET if eval_set is None else eval_set
    eval_ds = _open_option("--eval-set", eval_set, class_map, skip_bad) if int8 and eval_set else None
    out = _checked_out(Path(out)) if out else None  # before the model loads; the default path needs its size
    det = load_detector(model_spec)
    model = det.torch_model("export")
    size = size or det.input_size
    out = out or _checked_out(Path("runs/export") / (
        (model_spec if model_spec in BUNDLED_MODELS else Path(model_spec).stem) + "_{}x{}.onnx".format(*size_hw(size))))
    report = Path(str(out) + ".json")
    if report.is_file():
        try:
            report.unlink()
        except OSError as e:
            raise ConfigError("--out", f"{out}: cannot remove the previous report {report} ({e})") from None
    t = time.time()
    m = export_onnx(model, out, size, det.meta, opset)
    rep: dict[str, Any] = {"model": model_spec, "onnx": str(out), "opset": opset, "input_size": _plain(size),
                           "export_s": round(time.time() - t, 2), "outputs": m["outputs"]}
    try:
        rep["check"] = check_onnx(model, out, size, tolerance)
    except ExportError as e:
        raise ExportError(f"{e} (the file is kept for inspection, without a report)") from None
    rep["fps_fp32"] = onnx_fps(out, size, threads=threads, runs=fps_runs)
    log.info("exported %s -> %s (max |ort - torch| = %.2e, %.1f FPS)", model_spec, out,
             rep["check"]["max_abs_diff"], rep["fps_fp32"]["fps"])
    if int8:
        q_path = out.with_name(out.stem + "_int8.onnx")
        rep["int8"] = quantize_int8(out, q_path, size, int8_mode, calib_ds, class_map)
        rep["int8"]["fps"] = onnx_fps(q_path, size, threads=threads, runs=fps_runs)
        if eval_ds is not None:
            before = ap50_of(str(out), eval_ds, size)
            after = ap50_of(str(q_path), eval_ds, size)
            rep["int8"]["accuracy"] = {"eval_set": eval_set, "fp32": before, "int8": after,
                                       "AP50_loss": (before["AP50"] or 0.0) - (after["AP50"] or 0.0)}
    report.write_text(json.dumps(rep, indent=2))
    return rep
