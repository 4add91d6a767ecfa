"""Run a trained detector on image files: boxes as JSON and annotated images.

Models are named by a path to weights saved with ``agrinav.perception.models.save_model`` (``best.pt``,
``model.pt``), a training checkpoint (``last.pt``), ``"bundled"`` (``src/agrinav/weights/bundled.pt``) or
an ONNX file written by ``agrinav export`` (its raw head outputs are decoded by the same
``postprocess`` as the PyTorch model; the architecture is read from the ONNX metadata).

Pre-processing is the data layer's evaluation transform: RGB uint8 image, resized to the model's
input (antialiased bilinear, no letterbox), ``x = (v / 255 - mean) / std`` with the ImageNet mean and
std. Boxes come back in the original image's pixels: ``x_orig = x_in * W / S``, ``y_orig = y_in * H / S``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agrinav.labels import CLASS_NAMES, RICE, WEED
from agrinav.perception.thresholds import NMS_IOU, SCORE_THRESHOLDS

log = logging.getLogger("agrinav.perception.detect")

COLORS_RGB = {RICE: (40, 200, 40), WEED: (230, 40, 40)}
#: what a model spec can be, for every command's --model help
MODEL_HELP = ("weights file (best.pt / model.pt / last.pt), an exported .onnx, or a bundled model: 'bundled' "
              "(fast) or 'bundled-accurate' (docs/MODEL_CARD.md)")
#: the flip TTA modes (agrinav.perception.models.tta.FLIP_MODES, which imports torch; a test keeps them equal)
TTA_MODES = ("none", "hflip", "flips")


def size_hw(size) -> tuple[int, int]:
    """A network input size, S or [h, w], as (h, w)."""
    if isinstance(size, (list, tuple)):
        return int(size[0]), int(size[1])
    return int(size), int(size)


class DetectError(ValueError):
    """A model or image that cannot be used; the message names the file."""


_TRANSFORMS: dict = {}


def preprocess(image: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """HxWx3 uint8 RGB -> float32 [3,h,w] network input: the data layer's evaluation transform
    (``build_transforms(size, train=False)``: antialiased bilinear resize, /255, ImageNet normalisation),
    so detection sees exactly what evaluation and training saw."""
    import torch
    from torchvision import tv_tensors

    from agrinav.perception.data.augment import build_transforms

    key = size if isinstance(size, int) else tuple(int(v) for v in size)
    if key not in _TRANSFORMS:
        _TRANSFORMS[key] = build_transforms(key, train=False, augment=False)
    h, w = image.shape[:2]
    arr = image if image.flags.writeable and image.flags.c_contiguous else np.array(image, copy=True, order="C")
    img = tv_tensors.Image(torch.from_numpy(arr).permute(2, 0, 1).contiguous())
    target = {"boxes": tv_tensors.BoundingBoxes(torch.zeros((0, 4)), format="XYXY", canvas_size=(h, w)),
              "labels": torch.zeros(0, dtype=torch.int64)}
    out, _ = _TRANSFORMS[key](img, target)
    return out.as_subclass(torch.Tensor).numpy().astype(np.float32)


def read_image(path: str | Path, exif_orient: bool = False) -> np.ndarray:
    """Read an image file as HxWx3 uint8 RGB; DetectError naming the file if it cannot be decoded.
    ``exif_orient``: turn it as its EXIF orientation tag says (a phone photo stored sideways comes out as
    every viewer shows it); by default the pixels are taken as stored, as the dataset readers do."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    from agrinav.perception.data.sample import pil_to_rgb8

    p = Path(path)
    if p.is_dir():
        raise DetectError(f"{p}: is a directory, not an image file")
    if not p.is_file():
        raise DetectError(f"{p}: no such image file")
    try:
        with Image.open(p) as im:
            im.load()
            return pil_to_rgb8(ImageOps.exif_transpose(im) if exif_orient else im)
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError, SyntaxError) as e:
        # DecompressionBombError: over PIL's pixel limit (about 179 MP), e.g. a forged header
        raise DetectError(f"{p}: cannot decode image ({e})") from None


#: file suffixes read as videos (OpenCV's FFmpeg backend): every ``every``-th frame is one detection frame
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm")


@dataclass(frozen=True)
class Frame:
    """One image to run the detector on: a file, or frame ``index`` (at ``time_s``) of a video."""

    path: Path
    index: int | None = None  # video frame number (0-based); None: an image file
    time_s: float | None = None

    @property
    def name(self) -> str:
        """What the outputs and logs call it: the file, or ``video.mp4#123``."""
        return str(self.path) if self.index is None else f"{self.path}#{self.index}"

    @property
    def stem(self) -> str:
        return self.path.stem if self.index is None else f"{self.path.stem}_f{self.index:06d}"


def expand_inputs(paths: Sequence[str | Path]) -> list[Path]:
    """The files ``agrinav detect`` reads, in order: each path as given, or for a folder its image files
    (the dataset readers' photo suffixes, ``IMAGE_EXTENSIONS``, sorted by name; not its subfolders, nor
    other files such as PDFs or notes). DetectError for a folder without an image file."""
    from agrinav.perception.data.sample import IMAGE_EXTENSIONS

    suffixes = set(IMAGE_EXTENSIONS)
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in suffixes)
            if not found:
                raise DetectError(f"{p}: the folder holds no image file (its subfolders are not read; name them too)")
            log.info("%s: %d image files", p, len(found))
            out += found
        else:  # a missing file is named by check_input (and skipped with --skip-bad, as an unreadable one)
            out.append(p)
    return out


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def video_frames(path: str | Path, every: int = 1):
    """Yield ``(Frame, HxWx3 uint8 RGB)`` for frames 0, ``every``, 2 * ``every``, ... of a video file
    (OpenCV). DetectError naming the file when it cannot be opened or holds no frame."""
    import cv2

    p = Path(path)
    cap = cv2.VideoCapture(str(p))
    try:
        if not cap.isOpened():
            raise DetectError(f"{p}: cannot open the video (not a video, or a codec OpenCV's FFmpeg lacks)")
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        k = 0
        while True:
            ok = cap.grab()
            if not ok:
                break
            if k % every == 0:
                ok, bgr = cap.retrieve()
                if not ok or bgr is None:
                    raise DetectError(f"{p}: frame {k} cannot be decoded")
                t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if fps <= 0 else k / fps
                yield Frame(p, k, round(float(t), 4)), np.ascontiguousarray(bgr[..., ::-1])
            k += 1
        if k == 0:
            raise DetectError(f"{p}: the video holds no frame that can be decoded")
    finally:
        cap.release()


def check_input(path: Path) -> None:
    """Decode ``path`` once (an image; a video's first frame) and forget it: DetectError when it cannot be
    read, so that a bad file stops ``agrinav detect`` before it writes anything."""
    if not path.exists():
        raise DetectError(f"{path}: no such image, video or folder")
    if is_video(path):
        for _ in video_frames(path):
            return
    else:
        read_image(path)


@dataclass
class LoadedDetector:
    """A detector ready to run: the PyTorch model (for ``postprocess`` and, without ``session``, inference)."""

    model: Any
    meta: dict
    input_size: Any  # S (square) or (h, w)
    source: str
    session: Any = None  # onnxruntime.InferenceSession when the model is an ONNX file
    output_names: list[str] = field(default_factory=list)
    device: Any = None
    tta: str = "none"  # flip test-time augmentation (agrinav.perception.models.tta.FLIP_MODES); see use_tta

    def use_tta(self, mode: str | None) -> "LoadedDetector":
        """Run every pass as flip TTA ``mode`` ("none", "hflip": 2 passes, "flips": 4;
        :mod:`agrinav.perception.models.tta`) from now on; DetectError naming the model where its
        anchors or input size cannot be mirrored. Returns self."""
        mode = mode or "none"
        if mode not in TTA_MODES:
            raise DetectError(f"--tta {mode!r}: must be one of {', '.join(TTA_MODES)}")
        self.check_size(self.input_size, tta=mode)
        self.tta = mode
        return self

    def check_size(self, size, tta: str | None = None) -> None:
        """DetectError where this detector cannot run at the input ``size`` (S or (h, w)): another size
        than a fixed-size ONNX graph takes, or, with flip TTA (``tta``, default :attr:`tta`), a size whose
        anchor grid the flips cannot mirror. Called before any data is read."""
        h, w = size_hw(size)
        if self.session is not None:
            graph_hw = list(self.session.get_inputs()[0].shape)[-2:]
            if all(isinstance(v, int) for v in graph_hw) and graph_hw != [h, w]:
                raise DetectError(f"--size {size}: {self.source} is an ONNX graph for {graph_hw[0]} x {graph_hw[1]} "
                                  f"px inputs; leave --size out, or export the weights at that size "
                                  f"(agrinav export --size)")
        tta = self.tta if tta is None else tta
        if tta != "none":
            from agrinav.perception.models.tta import TTAError, tta_layout

            try:
                tta_layout(self.model, h, w)
            except TTAError as e:
                raise DetectError(f"{self.source}: --tta {tta}: {e}") from None

    def torch_model(self, purpose: str):
        """The PyTorch model with its trained weights; for an ONNX file (whose twin only decodes, its weights
        untrained) a DetectError naming the file and ``purpose``."""
        if self.session is not None:
            raise onnx_refused(self.source, purpose)
        return self.model

    def raw_outputs(self, images):
        """Raw head outputs dict for a [B,3,S,S] float tensor (PyTorch or onnxruntime), averaged over the
        flips of :attr:`tta` where set (:meth:`use_tta`)."""
        if self.tta == "none":
            return self._one_pass(images)
        from agrinav.perception.models.tta import TTAError, flip_tta

        try:
            return flip_tta(self._one_pass, images, self.model, self.tta)
        except TTAError as e:  # e.g. an input size (--size) whose cells the flip does not map onto themselves
            raise DetectError(f"{self.source}: --tta {self.tta}: {e}") from None

    def _one_pass(self, images):
        """One pass of the network on a batch: the PyTorch model, or the ONNX session."""
        import torch

        if self.session is None:
            self.model.eval()
            with torch.no_grad():
                return self.model(images.to(self.device or "cpu", memory_format=torch.channels_last))
        try:
            res = self.session.run(None, {self.session.get_inputs()[0].name: images.cpu().numpy().astype(np.float32)})
        except Exception as e:  # e.g. a graph whose input size is not the one its metadata names
            raise DetectError(f"{self.source}: onnxruntime failed on a {list(images.shape)} input "
                              f"({type(e).__name__}: {e})") from None
        return {k: torch.from_numpy(np.asarray(v)) for k, v in zip(self.output_names, res)}

    def batch_predictor(self, score_threshold: float | dict | None = None, max_detections: int = 100,
                        nms_iou: float | None = None, candidate_limit: int | None = None):
        """Callable images -> postprocessed detections (input pixels); ``score_threshold``: one value for
        both classes, a {label: threshold} dict, or None for the weights' saved deployment thresholds
        (default rice 0.25, weed 0.15); ``nms_iou`` None: the weights' saved NMS overlap (default 0.45);
        ``candidate_limit``: keep up to this many candidates before NMS instead of the model's default
        ``pre_nms_top_k``. Each result's ``num_candidates`` says how many there were: above the limit, some
        were dropped unseen, and the spraying path refuses the frame (its rice veto must see every box)."""
        post = self._postprocessor(score_threshold, max_detections, nms_iou, candidate_limit)

        def run(images):
            import torch

            with torch.no_grad():
                return post(self._outputs(images))

        return run

    def multi_predictor(self, *calls: dict):
        """Callable images -> one list of detections per entry of ``calls`` (each a dict of
        :meth:`batch_predictor`'s arguments), from one forward pass: the network runs once, each call's
        post-processing on its outputs."""
        posts = [self._postprocessor(**c) for c in calls]

        def run(images):
            import torch

            with torch.no_grad():
                outs = self._outputs(images)
                return tuple(post(outs) for post in posts)

        return run

    def _outputs(self, images) -> dict:
        """The network's raw outputs for a batch (ONNX or PyTorch), with what the ONNX graph lacks."""
        outs = self.raw_outputs(images)
        if self.session is not None:
            for k, v in self._static_outputs(images).items():
                outs.setdefault(k, v)
        return outs

    def _postprocessor(self, score_threshold: float | dict | None = None, max_detections: int = 100,
                       nms_iou: float | None = None, candidate_limit: int | None = None):
        """outputs -> detections, with :meth:`batch_predictor`'s arguments resolved."""
        if isinstance(score_threshold, dict):
            thr = {int(k): float(v) for k, v in score_threshold.items()}
        elif score_threshold is not None:
            thr = {label: score_threshold for label in CLASS_NAMES}
        else:
            thr = {int(k): float(v) for k, v in self.meta.get("score_thresholds", SCORE_THRESHOLDS).items()}
        if nms_iou is None:
            nms_iou = float(self.meta.get("nms_iou", NMS_IOU))
        cap = {} if candidate_limit is None else {"pre_nms_top_k": int(candidate_limit)}
        return lambda outs: self.model.postprocess(outs, score_thresholds=thr, nms_iou=nms_iou,
                                                   max_detections=max_detections, **cap)

    def _static_outputs(self, images) -> dict:
        """Outputs the ONNX graph does not carry (e.g. ``image_size``), from the PyTorch twin at this size."""
        import torch

        key = tuple(images.shape[-2:])
        cache = self.__dict__.setdefault("_static_cache", {})
        if key not in cache:
            with torch.no_grad():
                ref = self.model(torch.zeros(1, 3, *key))
            cache[key] = {k: v for k, v in ref.items() if k not in self.output_names}
        return cache[key]

    def predict(self, image: np.ndarray, score_threshold: float | dict | None = None,
                max_detections: int = 100, candidate_limit: int | None = None) -> dict:
        """Detections of one HxWx3 uint8 RGB image in its own pixels (numpy arrays, plus the int
        ``num_candidates``); ``candidate_limit`` as in :meth:`batch_predictor`."""
        import torch

        x = torch.from_numpy(preprocess(image, self.input_size))[None]
        d = self.batch_predictor(score_threshold, max_detections, candidate_limit=candidate_limit)(x)[0]
        return to_image_pixels(d, tuple(x.shape[-2:]), image.shape[:2])


def to_image_pixels(d: dict, input_hw: tuple[int, int], image_hw: tuple[int, int]) -> dict:
    """One image's post-processed detections (tensors, in the network input's pixels ``input_hw``) as numpy
    arrays in the image's own pixels ``image_hw``: boxes scaled, then clipped to the image; ``num_candidates``
    kept where given."""
    (ih, iw), (h, w) = input_hw, image_hw
    sx, sy = float(w) / float(iw), float(h) / float(ih)
    b = d["boxes"].detach().cpu().double().numpy().reshape(-1, 4) * np.array([sx, sy, sx, sy])
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, float(w))
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, float(h))
    out = {"boxes": b, "scores": d["scores"].detach().cpu().double().numpy().reshape(-1),
           "labels": d["labels"].detach().cpu().numpy().astype(np.int64).reshape(-1)}
    if "num_candidates" in d:
        out["num_candidates"] = int(d["num_candidates"])
    return out


def _size(v):
    """Stored size (int or [h, w]) -> int or (h, w) tuple."""
    if isinstance(v, (list, tuple)):
        return (int(v[0]), int(v[1])) if int(v[0]) != int(v[1]) else int(v[0])
    return int(v)


def _load_checkpoint(path: Path, device):
    """A training checkpoint (last.pt) -> (model, meta); read without running any code in the file."""
    from agrinav import config as cfglib
    from agrinav.perception.models import check_finite
    from agrinav.perception.train import TrainConfig, build_from_config, load_checkpoint, weights_meta

    ck = load_checkpoint(path, map_location="cpu")
    check_finite(ck["model"], path)
    cfg = cfglib.from_dict(TrainConfig, ck["config"])
    model = build_from_config(cfg, ck["input_size"], init=False)
    model.load_state_dict(ck["model"])
    return model, weights_meta(cfg, ck["input_size"], {"epoch": ck.get("epoch")})


def onnx_refused(spec: str | Path, purpose: str) -> DetectError:
    """The error for an ONNX file given where ``purpose`` needs the PyTorch weights (export, the
    detection benchmark): the file holds no weights to export from."""
    return DetectError(f"{spec} is an ONNX file; {purpose} needs the PyTorch weights it was exported from "
                       f"(a .pt file or a bundled model's name)")


def load_detector(spec: str | Path, device=None, tta: str | None = None) -> LoadedDetector:
    """Load ``spec`` (weights path, checkpoint, a bundled model's name or .onnx) as a :class:`LoadedDetector`;
    ``tta``: a flip test-time augmentation mode (:meth:`LoadedDetector.use_tta`; None: none)."""
    import torch

    from agrinav.perception import models

    dev = torch.device(device) if device is not None else torch.device("cpu")
    spec_s = str(spec)
    if spec_s.lower().endswith(".onnx"):
        return load_onnx_detector(spec_s).use_tta(tta)
    bundled = spec_s in models.BUNDLED_MODELS
    if not bundled and Path(spec_s).is_dir():
        raise DetectError(f"{spec_s}: is a directory, not a model file")
    if not bundled and not Path(spec_s).is_file():
        raise DetectError(f"{spec_s}: no such model file (give a weights path or a bundled model: "
                          f"{', '.join(models.BUNDLED_MODELS)})")
    try:
        model, meta = models.load_model(spec_s)
    except models.BrokenWeightsError as e:  # a weights file, damaged: no checkpoint to fall back to
        raise DetectError(str(e)) from None
    except Exception as first:
        if bundled:
            raise DetectError(f"{spec_s} model: cannot load ({first})") from None
        try:
            model, meta = _load_checkpoint(Path(spec_s), dev)
        except models.BrokenWeightsError as e:
            raise DetectError(str(e)) from None
        except Exception:
            raise DetectError(f"{spec_s}: not a model file saved by agrinav ({type(first).__name__}: {first})") from None
    meta = dict(meta or {})
    size = _size(meta.get("input_size") or getattr(model, "config", {}).get("input_size", 512))
    # NHWC weights and inputs: about 1.4-1.7x faster convolutions on CPU (same numbers to float rounding)
    model.to(dev, memory_format=torch.channels_last).eval()
    return LoadedDetector(model=model, meta=meta, input_size=size, source=spec_s, device=dev).use_tta(tta)


def load_onnx_detector(path: str | Path, threads: int = 0) -> LoadedDetector:
    """An ONNX file from ``agrinav export``: the session plus a PyTorch twin (built from the metadata) whose
    ``postprocess`` decodes the raw outputs."""
    import onnx
    import onnxruntime as ort

    from agrinav.perception import models

    p = Path(path)
    if p.is_dir():
        raise DetectError(f"{p}: is a directory, not an ONNX file")
    if not p.is_file():
        raise DetectError(f"{p}: no such ONNX file")
    if p.stat().st_size == 0:
        raise DetectError(f"{p}: empty file, not an ONNX model")
    try:
        proto = onnx.load(str(p), load_external_data=False)
    except Exception as e:
        raise DetectError(f"{p}: not an ONNX model ({e})") from None
    props = {x.key: x.value for x in proto.metadata_props}
    if "agrinav" not in props:
        raise DetectError(f"{p}: ONNX file has no agrinav metadata (export it with `agrinav export`)")
    try:
        meta = json.loads(props["agrinav"])
        twin = models.build_model(meta["model_name"], **meta["model_config"]).eval()
        size = _size(meta["input_size"])
    except Exception as e:
        raise DetectError(f"{p}: bad agrinav metadata ({type(e).__name__}: {e}); export the model again with "
                          f"`agrinav export`") from None
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    try:
        sess = ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise DetectError(f"{p}: onnxruntime cannot load it ({type(e).__name__}: {e})") from None
    graph_hw = list(sess.get_inputs()[0].shape)[-2:]
    want_hw = list(size) if isinstance(size, tuple) else [size, size]
    if all(isinstance(v, int) for v in graph_hw) and graph_hw != want_hw:
        raise DetectError(f"{p}: the graph takes {graph_hw[0]}x{graph_hw[1]} px inputs but its metadata says "
                          f"{want_hw[0]}x{want_hw[1]}; export the model again with `agrinav export`")
    return LoadedDetector(model=twin, meta=meta, input_size=size, source=str(p), session=sess,
                          output_names=[o.name for o in sess.get_outputs()])


def annotate(image: np.ndarray, det: dict, class_names: dict[int, str] | None = None) -> np.ndarray:
    """Draw detections on a copy of an RGB image (rice green, weed red, with class and score)."""
    import cv2

    names = class_names or CLASS_NAMES
    out = np.ascontiguousarray(image.copy())
    th = max(1, int(round(max(image.shape[:2]) / 400)))
    for b, s, lab in zip(det["boxes"], det["scores"], det["labels"]):
        c = COLORS_RGB.get(int(lab), (255, 255, 0))
        x1, y1, x2, y2 = [int(round(v)) for v in b]
        cv2.rectangle(out, (x1, y1), (x2, y2), c, th)
        txt = f"{names.get(int(lab), lab)} {s:.2f}"
        cv2.putText(out, txt, (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * th, c, th, cv2.LINE_AA)
    return out


def detections_json(path: str, det: dict, class_names: dict[int, str] | None = None) -> dict:
    names = class_names or CLASS_NAMES
    return {"image": str(path),
            "labels": [int(v) for v in det["labels"]],
            "names": [names.get(int(v), str(v)) for v in det["labels"]],
            "scores": [round(float(v), 5) for v in det["scores"]],
            "xyxy": [[round(float(c), 2) for c in b] for b in det["boxes"]]}


def run_detect(images: Sequence[str | Path], model_spec: str = "bundled", out_dir: str | Path = "runs/detect",
               score_threshold: float | None = None, device=None, skip_bad: bool = False,
               skipped: list | None = None, voc: bool = False, every: int = 1, progress: bool = True,
               exif_orient: bool = False, rank: bool = False, coco: bool = False, tiles: str | None = None,
               whole_frame: bool = True, tta: str | None = None) -> list[dict]:
    """The ``detect`` command: per image ``<stem>.json`` and ``<stem>_det.png`` under ``out_dir``, plus
    ``detections.json`` with all of them (each entry's ``outputs`` names its two files). Two images with
    the same stem (``a/x.jpg``, ``b/x.jpg``) get ``x``, ``x_2``, ... (in the order given, skipping a
    name already used, ``detections`` and ``skipped`` included, and one whose output would overwrite an
    input image) so that none overwrites another. An ``out_dir`` that cannot be a folder is refused
    before the model loads.

    ``images``: image files, folders (their image files, sorted by name; not subfolders) and video files
    (``VIDEO_SUFFIXES``; frames 0, ``every``, 2 * ``every``, ... each named ``<stem>_f<frame>``, with
    ``frame`` and ``time_s`` in its entry). One frame is in memory at a time.

    Uses the deployment thresholds unless ``score_threshold``. Every input is decoded once before the
    model runs (a video: its first frame), so an unreadable one stops the command before anything is
    written, unless ``skip_bad``: then it is left out, logged, appended to ``skipped``
    ({"image", "problem"}) and listed in ``skipped.json``; DetectError if none is left. (A video that
    breaks off after its first frame ends there, with a warning.)
    ``voc``: also write the detections as a Pascal VOC folder ``out_dir/voc`` (``images/<stem>.png`` as
    decoded, ``annotations/<stem>.xml``, the scores as ``box_scores`` in each file's ``<agrinav_meta>``):
    pre-labels to correct in a labelling tool, and a dataset ``voc:OUT/voc`` for ``agrinav eval`` or
    ``train``; refused when ``out_dir/voc`` already holds files.
    ``coco``: the same pre-labels as a COCO folder ``out_dir/coco`` (``images/<stem>.png``,
    ``annotations.json`` written at the end, the scores in each image's ``agrinav_meta``), for the
    labelling tools that import COCO; a dataset ``coco:OUT/coco``; refused when it already holds files.
    ``exif_orient``: turn each image file as its EXIF orientation says before detecting (the boxes, the
    annotated image and the VOC copy are then in the turned frame; ``exif_orient`` in the entry says so);
    by default the pixels are used as stored.
    ``rank``: give each entry an ``uncertainty`` block and write ``rank.csv``, the frames most worth
    labelling first (:mod:`agrinav.perception.uncertainty`); without it an earlier run's ``rank.csv`` is
    removed.
    ``tiles``: a tile grid (``"2x2"``, ``"640px@0.25"``): the model runs on each frame's overlapping tiles
    (and on the whole frame with ``whole_frame``) and their boxes are merged onto the frame
    (:func:`agrinav.perception.tiling.predict_tiled`); ``tiles`` in each entry says so. A frame too small
    for the grid stops the command, naming it, or with ``skip_bad`` is left out and listed as above.
    ``tta``: flip test-time augmentation ("hflip": 2 passes a frame, "flips": 4;
    :mod:`agrinav.perception.models.tta`); ``tta`` in each entry says so."""
    from PIL import Image

    from agrinav.config import check_out_folder
    from agrinav.perception.data import DetectionDataset, write_voc
    from agrinav.perception.data.sample import Sample
    from agrinav.perception.uncertainty import RANK_COLUMNS, frame_uncertainty, rank_rows
    from agrinav.progress import bar

    if every < 1:
        raise DetectError(f"--every {every}: must be >= 1")
    out = check_out_folder(out_dir)
    if coco and (out / "coco").exists() and not (out / "coco").is_dir():
        raise DetectError(f"--coco: {out / 'coco'} is a file, where the COCO folder goes; move it or give another "
                          f"--out")
    if coco and (out / "coco").is_dir() and any((out / "coco").iterdir()):
        raise DetectError(f"--coco: {out / 'coco'} already holds a COCO folder (an earlier run's pre-labels would "
                          f"mix with these); remove it or give another --out")
    if voc and (out / "voc").exists() and not (out / "voc").is_dir():
        raise DetectError(f"--voc: {out / 'voc'} is a file, where the VOC folder goes; move it or give another --out")
    if voc and (out / "voc").is_dir() and any((out / "voc").iterdir()):
        raise DetectError(f"--voc: {out / 'voc'} already holds a VOC folder (an earlier run's pre-labels would mix "
                          f"with these); remove it or give another --out")
    from agrinav.perception.tiling import predict_tiled, tiles_option

    grid = tiles_option(tiles)
    files = expand_inputs(images)
    det = load_detector(model_spec, device=device, tta=tta)
    good, bad = [], []
    for p in bar(files, "checking inputs", progress):  # fail before writing anything
        try:
            check_input(p)
            good.append(p)
        except DetectError as e:
            if not skip_bad:
                raise
            why = str(e)
            bad.append({"image": str(p), "problem": why[len(f"{p}: "):] if why.startswith(f"{p}: ") else why})
            log.warning("skipped %s", e)
    if skipped is not None:
        skipped.extend(bad)
    if bad and not good:
        raise DetectError(f"none of the {len(bad)} images could be read (first: {bad[0]['problem']})")

    def write(what):  # read-only folder, a directory where a file goes, a full disk: one line
        try:
            what()
        except OSError as e:
            raise DetectError(f"--out {out}: cannot write ({e})") from None

    write(lambda: out.mkdir(parents=True, exist_ok=True))
    if bad:
        write(lambda: (out / "skipped.json").write_text(json.dumps(bad, indent=2)))
    elif (out / "skipped.json").is_file():  # an earlier run's list would describe this one wrongly
        write((out / "skipped.json").unlink)
    results, coco_samples = [], []
    names = {int(k): v for k, v in det.meta.get("class_names", CLASS_NAMES).items()}
    # the combined files' names: an image called detections.* or skipped.* becomes detections_2 / skipped_2
    taken: set[str] = {"detections", "skipped"}
    # with --out the input folder, no input is overwritten (an unreadable one skipped either)
    inputs = {p.resolve() for p in good} | {Path(b["image"]).resolve() for b in bad}

    def frames():
        for p in good:
            if not is_video(p):
                yield Frame(p), read_image(p, exif_orient=exif_orient)
                continue
            try:
                yield from video_frames(p, every)
            except DetectError as e:  # it decoded in the check: it broke off later
                log.warning("%s; its frames up to there are kept", e)

    for fr, img in bar(frames(), "detecting", progress, unit="frame"):
        if grid is None:
            d = det.predict(img, score_threshold=score_threshold)
        else:
            try:
                d = predict_tiled(det, img, grid, score_threshold=score_threshold, whole_frame=whole_frame)
            except DetectError as e:  # a frame too small for the grid: name it, or with skip_bad leave it out
                if not skip_bad:
                    raise DetectError(f"{fr.name}: {e}") from None
                log.warning("skipped %s: %s", fr.name, e)
                bad.append({"image": fr.name, "problem": str(e)})
                if skipped is not None:
                    skipped.append(bad[-1])
                write(lambda: (out / "skipped.json").write_text(json.dumps(bad, indent=2)))
                continue
        doc = detections_json(fr.name, d, names)
        if grid is not None:
            doc["tiles"] = {"grid": str(grid), "whole_frame": bool(whole_frame)}
        if det.tta != "none":
            doc["tta"] = det.tta
        if fr.index is not None:
            doc["video"], doc["frame"], doc["time_s"] = str(fr.path), fr.index, fr.time_s
        doc["width"], doc["height"] = int(img.shape[1]), int(img.shape[0])
        if exif_orient and fr.index is None:
            doc["exif_orient"] = True
        if rank:
            doc["uncertainty"] = frame_uncertainty(d["boxes"], d["scores"], d["labels"])
        stem = base = fr.stem
        k = 1
        while stem in taken or {(out / f"{stem}.json").resolve(), (out / f"{stem}_det.png").resolve()} & inputs:
            k += 1
            stem = f"{base}_{k}"
        taken.add(stem)
        doc["outputs"] = [f"{stem}.json", f"{stem}_det.png"]
        write(lambda: (out / f"{stem}.json").write_text(json.dumps(doc, indent=2)))
        write(lambda: Image.fromarray(annotate(img, d, names)).save(out / f"{stem}_det.png"))
        results.append(doc)
        if voc or coco:
            h, w = img.shape[:2]
            boxes = np.clip(np.asarray(d["boxes"], np.float64).reshape(-1, 4), 0, [w, h, w, h])
            # the pixels the model saw, as decoded (turned by EXIF only with exif_orient), so that the
            # boxes fit the written image in any tool, which honours no orientation tag on a PNG;
            # box_scores: a per-box list, which the readers keep in step with the boxes they keep.
            # Written frame by frame, so that no more than one image is held.
            sample = Sample(image_id=stem, path=None, image=img, width=int(w), height=int(h),
                            boxes=boxes, labels=np.asarray(d["labels"], np.int64),
                            meta={"source": f"agrinav detect --model {model_spec}"
                                            + (f" --tiles {grid}" + ("" if whole_frame else " --no-whole-frame")
                                               if grid is not None else "")
                                            + (f" --tta {det.tta}" if det.tta != "none" else ""),
                                  "box_scores": [round(float(v), 5) for v in d["scores"]]})
        if voc:
            write(lambda: write_voc(DetectionDataset([sample], name="agrinav detect", class_names=names), out / "voc"))
        if coco:  # the image now; the annotations, which reference it, once every frame is in
            png = out / "coco" / "images" / f"{stem}.png"
            write(lambda: png.parent.mkdir(parents=True, exist_ok=True))
            write(lambda: Image.fromarray(img).save(png))
            sample.path, sample.image = png, None
            coco_samples.append(sample)
    write(lambda: (out / "detections.json").write_text(json.dumps(results, indent=2)))
    if coco:
        from agrinav.perception.data import write_coco

        write(lambda: write_coco(DetectionDataset(coco_samples, name="agrinav detect", class_names=names),
                                 out / "coco" / "annotations.json", copy_images=False))
    if rank:
        import csv

        def rank_csv():
            with open(out / "rank.csv", "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=RANK_COLUMNS)
                w.writeheader()
                w.writerows(rank_rows(results))

        write(rank_csv)
    elif (out / "rank.csv").is_file():  # an earlier run's ranking would describe this one wrongly
        write((out / "rank.csv").unlink)
    return results
