"""Core detection-data types: :class:`Sample`, :class:`DetectionDataset`, :class:`DatasetError`.

Conventions (shared with the models and training code):

* labels: 1 = rice (the protected crop class; any crop, e.g. CWFID's carrot, maps here), 2 = weed;
  0 is never a label.
* boxes: ``[x1, y1, x2, y2]`` float32 pixels, origin at the top-left corner of the image, x to the
  right, y down, *pixel-edge* coordinates: a box covering pixel columns ``c0 .. c1`` inclusive is
  ``x1 = c0, x2 = c1 + 1``. Width is ``x2 - x1`` (no "+1" as in the old VOC devkit).
* images: H x W x 3 uint8 RGB numpy arrays.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from agrinav.labels import CLASS_NAMES, RICE, WEED  # noqa: F401  (re-exported: the data layer's contract)

log = logging.getLogger("agrinav.perception.data")

#: ImageNet normalisation (torchvision's values), applied after scaling pixels to [0, 1].
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

#: Input sizes named by the spec, as (height, width).
WEEDDET_SIZE: tuple[int, int] = (600, 1000)
LIGHTWEIGHT_CPU_SIZE: tuple[int, int] = (192, 192)
LIGHTWEIGHT_GPU_SIZE: tuple[int, int] = (512, 512)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class DatasetError(ValueError):
    """A problem with a dataset file. ``file`` names the file, ``problem`` says what is wrong."""

    def __init__(self, file: str | Path | None, problem: str):
        self.file = str(file) if file is not None else ""
        self.problem = problem
        super().__init__(f"{self.file}: {problem}" if self.file else problem)


# --------------------------------------------------------------------------------------------
# class names -> labels
# --------------------------------------------------------------------------------------------

#: Names (normalised: lower case, runs of spaces/hyphens/dots -> "_") that mean the crop class.
CROP_NAMES = frozenset(
    {"rice", "crop", "rice_plant", "rice_plants", "paddy", "paddy_rice", "oryza", "oryza_sativa",
     "rice_seedling", "carrot", "daucus_carota"}
)
#: Names that mean a weed, plus genus prefixes of common paddy weeds (a name whose first token
#: is one of these genera is a weed, e.g. "echinochloa_crus_galli", "cyperus_difformis").
WEED_NAMES = frozenset(
    {"weed", "weeds", "broadleaf", "broad_leaf", "sedge", "sedges", "grass", "grass_weed",
     "barnyard_grass", "barnyardgrass", "barnyard", "duck_salad", "pickerelweed", "false_daisy",
     "water_primrose", "arrowhead", "water_hyssop", "smallflower_umbrella_sedge", "rice_flatsedge",
     "jungle_rice", "junglerice", "sprangletop", "water_clover", "goosegrass", "crabgrass"}
)
WEED_GENERA = frozenset(
    {"monochoria", "cyperus", "echinochloa", "ludwigia", "sagittaria", "eclipta", "leptochloa",
     "fimbristylis", "sphenoclea", "marsilea", "alternanthera", "ammannia", "commelina", "paspalum",
     "scirpus", "schoenoplectus", "ischaemum", "digitaria", "eleusine", "lindernia", "bacopa",
     "heteranthera", "rotala", "aeschynomene", "ipomoea", "eleocharis", "oryza_rufipogon",
     "lolium", "rapistrum", "raphanus", "amaranthus", "chenopodium", "setaria"}
)


def normalise_class_name(name: str) -> str:
    """``"Echinochloa crus-galli"`` -> ``"echinochloa_crus_galli"``."""
    return re.sub(r"[\s\-\.\/]+", "_", name.strip().lower()).strip("_")


def default_label(name: str) -> int | None:
    """Label for a class name by the default mapping, or None if the name is unknown.

    rice / crop / Rice / carrot ... -> 1; weed / Weed / weed species and genera -> 2. WeedCOCO-style
    names ``"crop: oryza sativa"`` -> 1 and ``"weed: cyperus iria"`` -> 2.
    """
    raw = name.strip().lower()
    if raw.startswith("crop:"):
        return RICE
    if raw.startswith("weed:"):
        return WEED
    n = normalise_class_name(name)
    if n in CROP_NAMES:
        return RICE
    if n in WEED_NAMES:
        return WEED
    if n.split("_")[0] in WEED_GENERA or any(n.startswith(g) for g in WEED_GENERA if "_" in g):
        return WEED
    return None


#: the words a class map's value may use (``parse_class_map``); numbers 1 / 2 / 0 work too
CLASS_MAP_VALUES: dict[str, int | None] = {"rice": RICE, "crop": RICE, "weed": WEED, "ignore": None, "none": None}


def parse_class_map(entries, source: str = "class_map") -> dict[str, int | None]:
    """A class map from a dict ``{name: value}`` or a list of ``"NAME=VALUE"`` strings.

    VALUE is ``rice`` (or ``crop``, ``1``), ``weed`` (``2``) or ``ignore`` (``none``, ``0``, null: boxes
    of that class are dropped on purpose and counted). A bad entry raises :class:`DatasetError` naming
    ``source`` (if given) and the entry.
    """
    if entries is None:
        return {}
    pre = f"{source}: " if source else ""
    if isinstance(entries, dict):
        items = list(entries.items())
    else:
        items = []
        for e in entries:
            name, sep, value = str(e).rpartition("=")
            if not sep or not name.strip():
                raise DatasetError(None, f"{pre}{e!r} must look like NAME=rice|weed|ignore")
            items.append((name.strip(), value.strip()))
    out: dict[str, int | None] = {}
    for name, value in items:
        v = value.strip().lower() if isinstance(value, str) else value
        if v is None:
            out[str(name)] = None
        elif isinstance(v, str) and v in CLASS_MAP_VALUES:
            out[str(name)] = CLASS_MAP_VALUES[v]
        elif str(v) in ("0", "1", "2"):
            out[str(name)] = int(v) or None
        else:
            raise DatasetError(None, f"{pre}class {name!r} -> {value!r}: the value must be rice, weed or "
                                     f"ignore (or 1, 2, 0)")
    return out


def map_class(name: str, class_map: dict[str, int | None] | None = None) -> tuple[bool, int | None]:
    """Resolve a class name. Returns (known, label); label None with known=True means "ignore".

    ``class_map`` entries (matched exactly, then case-insensitively after normalisation) take
    precedence over the defaults; a value of ``None`` or ``0`` means: drop boxes of this class on
    purpose (counted in the report as ``ignored_class``).
    """
    if class_map:
        for key in (name, name.strip()):
            if key in class_map:
                v = class_map[key]
                return True, (int(v) if v else None)
        norm = {normalise_class_name(k): v for k, v in class_map.items()}
        n = normalise_class_name(name)
        if n in norm:
            v = norm[n]
            return True, (int(v) if v else None)
    lab = default_label(name)
    return (lab is not None), lab


# --------------------------------------------------------------------------------------------
# report of what was dropped
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class DropReport:
    """What a reader dropped, clipped or skipped, and why: ``counts[reason]`` and per-file entries.

    Reasons used by the readers:
      ``degenerate_box``     box width or height <= min_box_size_px after clipping (spec Stage 2 rule)
      ``clipped_box``        box partly outside the image, clipped to it (kept)
      ``ignored_class``      class mapped to None/0 in class_map (dropped on purpose)
      ``no_valid_box``       image excluded: no valid box left (spec Stage 2 rule)
      ``size_from_image``    XML had no/zero <size>; the image header's size was used
      ``unmatched_image``    an image with no annotation file (not a sample)
      ``unmatched_annotation`` an annotation with no image (not a sample)
      ``duplicate_basename`` a file whose basename another pair in its folder (or archive) already uses: left out
      ``crowd_difficult``    COCO iscrowd annotation, read as a difficult box (ignored in evaluation and
                             training, as COCO's protocol ignores crowd regions)
      ``skipped_bad``        a bad file skipped because skip_bad=True (see DetectionDataset.skipped)
    """

    counts: Counter = dataclasses.field(default_factory=Counter)
    entries: list[tuple[str, str, str]] = dataclasses.field(default_factory=list)  # (file, reason, detail)

    def add(self, file: str | Path, reason: str, detail: str = "") -> None:
        self.counts[reason] += 1
        self.entries.append((str(file), reason, detail))

    def extend(self, other: "DropReport") -> None:
        self.counts.update(other.counts)
        self.entries.extend(other.entries)

    def to_dict(self) -> dict:
        return {"counts": dict(self.counts),
                "entries": [{"file": f, "reason": r, "detail": d} for f, r, d in self.entries]}

    def summary(self) -> str:
        if not self.counts:
            return "nothing dropped"
        return ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items()))


# --------------------------------------------------------------------------------------------
# Sample / DetectionDataset
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Sample:
    """One annotated image. ``image`` is set for in-memory (synthetic) data, else ``path``."""

    image_id: str
    path: Path | None
    image: np.ndarray | None
    width: int
    height: int
    boxes: np.ndarray  # (K, 4) float32 [x1, y1, x2, y2] pixels
    labels: np.ndarray  # (K,) int64 in {1, 2}
    meta: dict = dataclasses.field(default_factory=dict)
    #: (K,) bool: Pascal VOC's ``difficult`` flag (COCO: ``iscrowd``). A difficult box is neither a miss
    #: nor a match in evaluation (detections on it are ignored, as the VOC and COCO protocols do) and its
    #: anchors are ignored in training. None = no box is difficult.
    difficult: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 4)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        if len(self.boxes) != len(self.labels):
            raise DatasetError(self.path or self.image_id,
                               f"{len(self.boxes)} boxes but {len(self.labels)} labels")
        d = np.zeros(len(self.labels), bool) if self.difficult is None else np.asarray(self.difficult, bool).reshape(-1)
        if len(d) != len(self.labels):
            raise DatasetError(self.path or self.image_id, f"{len(self.labels)} boxes but {len(d)} difficult flags")
        self.difficult = d

    @property
    def source(self) -> str:
        """Where the user finds this sample's image: the archive member (``export.zip:images/IMG.jpg``)
        for one read from a zip or tar (``path`` is then a temporary copy, gone when the process ends),
        else ``path``; '' for an in-memory image. A tile (:mod:`.tiles`) adds its window:
        ``field/a.jpg [tile 576,0-1296,537]``."""
        member = (self.meta or {}).get("archive_member")
        where = str(member) if member else (str(self.path) if self.path is not None else "")
        w = self.window
        return f"{where} [tile {w[0]},{w[1]}-{w[2]},{w[3]}]" if where and w is not None else where

    @property
    def window(self) -> tuple[int, int, int, int] | None:
        """``(x0, y0, x1, y1)``: the pixels of the file at ``path`` this sample is (a tile,
        :mod:`.tiles`), or None for the whole file."""
        t = (self.meta or {}).get("tile")
        return tuple(int(v) for v in t["window"]) if isinstance(t, dict) and "window" in t else None

    @property
    def has_weed(self) -> bool:
        return bool(np.any(self.labels == WEED))

    @property
    def has_rice(self) -> bool:
        return bool(np.any(self.labels == RICE))


def pil_to_rgb8(im) -> np.ndarray:
    """A PIL image as H x W x 3 uint8 RGB. 16-bit and 32-bit grey (PIL modes ``I;16*``, ``I``) are
    scaled from 0-65535 to 0-255, float grey (``F``) from 0-1 when its values lie there (else clipped
    to 0-255); every other mode goes through PIL's ``convert("RGB")``. (PIL's own conversion of a
    16-bit image clips every value above 255, so such a frame would read as white.)"""
    if im.mode.startswith("I;16") or im.mode == "I":
        g = np.asarray(im).astype(np.float64) / 257.0
    elif im.mode == "F":
        g = np.asarray(im, dtype=np.float64)
        g = g * 255.0 if np.nanmax(g, initial=0.0) <= 1.0 else g
    else:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)
    g = np.clip(np.nan_to_num(g), 0.0, 255.0).round().astype(np.uint8)
    return np.ascontiguousarray(np.repeat(g[..., None], 3, axis=2))


def read_image_rgb(path: str | Path, expect_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image file as H x W x 3 uint8 RGB; DatasetError naming the file if unreadable.

    ``expect_size`` = (width, height) from the annotation: a mismatch raises, except when the file
    carries an EXIF orientation whose transpose gives the expected size (then it is applied).
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    p = Path(path)
    try:
        with Image.open(p) as im:
            im.load()
            if expect_size is not None and im.size != tuple(expect_size):
                t = ImageOps.exif_transpose(im)
                if t.size == tuple(expect_size):
                    im = t
                else:
                    raise DatasetError(p, f"image is {im.size[0]}x{im.size[1]} px but the annotation "
                                          f"says {expect_size[0]}x{expect_size[1]}")
            arr = pil_to_rgb8(im)
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(p, "image file not found") from None
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, SyntaxError, ValueError) as e:
        raise DatasetError(p, f"corrupt or unreadable image ({type(e).__name__}: {e})") from None
    return arr


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from the image header (cheap); DatasetError if it is not an image."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    try:
        with Image.open(p) as im:
            return int(im.size[0]), int(im.size[1])
    except FileNotFoundError:
        raise DatasetError(p, "image file not found") from None
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, SyntaxError, ValueError) as e:
        raise DatasetError(p, f"corrupt or unreadable image ({type(e).__name__}: {e})") from None


def exif_turned(path: str | Path) -> bool:
    """Whether the image's EXIF orientation turns it by 90 degrees (tags 5-8), so that an annotation of
    the photo as displayed gives its width and height swapped. False when unreadable or untagged."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.getexif().get(0x0112, 1)) in (5, 6, 7, 8)
    except (OSError, ValueError, SyntaxError, TypeError):
        return False


class DetectionDataset:
    """A list of :class:`Sample` plus what was skipped/dropped while reading it.

    Attributes: ``samples``, ``class_names`` ({1: "rice", 2: "weed"}), ``name``,
    ``skipped`` (list of (file, reason) for bad files skipped with skip_bad=True),
    ``report`` (:class:`DropReport`).
    """

    def __init__(self, samples: Iterable[Sample], name: str = "dataset",
                 class_names: dict[int, str] | None = None,
                 skipped: list[tuple[str, str]] | None = None,
                 report: DropReport | None = None):
        self.samples: list[Sample] = list(samples)
        self.name = name
        self.class_names = dict(class_names or CLASS_NAMES)
        self.skipped: list[tuple[str, str]] = list(skipped or [])
        self.report = report if report is not None else DropReport()

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> Sample:
        return self.samples[i]

    def __iter__(self):
        return iter(self.samples)

    def __repr__(self) -> str:
        return f"DetectionDataset({self.name!r}, {len(self)} images)"

    def load_image(self, i: int) -> np.ndarray:
        """H x W x 3 uint8 RGB image of sample ``i``; DatasetError naming the file if corrupt."""
        s = self.samples[i]
        if s.image is not None:
            return s.image
        if s.path is None:
            raise DatasetError(s.image_id, "sample has neither an in-memory image nor a path")
        try:
            if s.window is not None:  # a tile: its window of the whole file, which its neighbours share
                x0, y0, x1, y1 = s.window
                last = getattr(self, "_last_file", None)  # the tiles of one file come one after another
                if last is None or last[0] != s.path:
                    last = (s.path, read_image_rgb(s.path, expect_size=tuple(s.meta["tile"]["image_size"])))
                    self._last_file = last
                return np.array(last[1][y0:y1, x0:x1])  # a copy: a caller may write into it
            return read_image_rgb(s.path, expect_size=(s.width, s.height))
        except DatasetError as e:  # an image read from a zip/tar is named as its member, not its temporary copy
            if s.meta.get("archive_member"):
                raise DatasetError(s.source, e.problem) from None
            raise

    def decoded(self, skip_bad: bool = False, progress: bool = False, each=None) -> "DetectionDataset":
        """This dataset after decoding every file-backed image once (the indexing read only headers, so a
        truncated JPEG or an image whose pixels do not match its annotation's size shows only now).
        A bad image raises :class:`DatasetError` naming it, or with ``skip_bad`` leaves the dataset, listed
        in ``skipped`` and counted as ``skipped_bad``. Returns ``self`` when nothing was left out.
        ``each(sample, image)``: called with every image kept (in-memory ones too), so that a caller
        that needs the pixels (a hash) does not decode them a second time."""
        from agrinav.progress import bar

        keep, log = [], logging.getLogger("agrinav.perception.data")
        for i in bar(range(len(self.samples)), f"decoding {self.name}", progress):
            try:
                if self.samples[i].image is None or each is not None:
                    image = self.load_image(i)
                    if each is not None:
                        each(self.samples[i], image)
                keep.append(i)
            except DatasetError as e:
                if not skip_bad:
                    raise
                self.skipped.append((e.file, e.problem))
                self.report.add(e.file, "skipped_bad", e.problem)
                log.warning("skipped %s: %s", e.file, e.problem)
        return self if len(keep) == len(self.samples) else self.subset(keep, name=self.name)

    def subset(self, indices: Sequence[int], name: str | None = None) -> "DetectionDataset":
        """A dataset over ``samples[i] for i in indices`` (samples are shared, not copied)."""
        return DetectionDataset([self.samples[int(i)] for i in indices], name=name or f"{self.name}[subset]",
                                class_names=self.class_names, skipped=self.skipped, report=self.report)

    def stats(self) -> dict:
        """Images, boxes per class, images containing each class, weed:rice ratio, box sizes."""
        from .stats import dataset_stats

        return dataset_stats(self)


def collect_samples(items: Iterable, make_sample, skip_bad: bool, report: "DropReport",
                    log: logging.Logger | None = None) -> tuple[list["Sample"], list[tuple[str, str]]]:
    """Build samples with ``make_sample(item)`` (None = nothing usable in that item), the one way every
    reader treats bad files: a :class:`DatasetError` propagates, or with ``skip_bad`` the file is
    skipped, counted in ``report`` as ``skipped_bad`` and listed in the returned ``skipped``."""
    samples: list[Sample] = []
    skipped: list[tuple[str, str]] = []
    for item in items:
        try:
            s = make_sample(item)
        except DatasetError as e:
            if not skip_bad:
                raise
            skipped.append((e.file, e.problem))
            report.add(e.file, "skipped_bad", e.problem)
            (log or logging.getLogger("agrinav.perception.data")).warning("skipped %s: %s", e.file, e.problem)
            continue
        if s is not None:
            samples.append(s)
    return samples, skipped


def merge(datasets: Sequence[DetectionDataset], name: str | None = None) -> DetectionDataset:
    """Concatenate datasets (e.g. several Roboflow exports); image_ids must stay unique."""
    samples: list[Sample] = []
    seen: set[str] = set()
    report = DropReport()
    skipped: list[tuple[str, str]] = []
    for d in datasets:
        for s in d.samples:
            if s.image_id in seen:
                raise DatasetError(s.path or s.image_id, f"duplicate image_id {s.image_id!r} when merging")
            seen.add(s.image_id)
            samples.append(s)
        report.extend(d.report)
        skipped.extend(d.skipped)
    return DetectionDataset(samples, name=name or "+".join(d.name for d in datasets),
                            skipped=skipped, report=report)


def per_box_meta(meta: dict, n_before: int, n_after: int, kept: Sequence[int] | None = None) -> dict:
    """``meta`` with its per-box lists (keys ``box_*``, e.g. the synthetic generator's ``box_kinds``,
    ``box_truncation``, ``agrinav detect``'s ``box_scores``) kept in step with the boxes a reader kept:
    ``kept`` lists the original index of each kept box. A list whose length is not ``n_before``, or any
    per-box list when boxes were dropped and ``kept`` is not given, is left out: it could no longer be
    matched to the boxes."""
    if n_before == n_after and kept is None:
        return meta
    out = {}
    for k, v in meta.items():
        if not (k.startswith("box_") and isinstance(v, list)):
            out[k] = v
        elif kept is not None and len(v) == n_before and len(kept) == n_after:
            out[k] = [v[i] for i in kept]
        elif n_before == n_after and len(v) == n_before:
            out[k] = v
    return out


def clean_boxes(boxes: np.ndarray, labels: np.ndarray, width: int, height: int, file: str | Path,
                report: DropReport, min_box_size_px: float = 1.0, difficult: np.ndarray | None = None,
                kept: list[int] | None = None,
                box_names: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Apply the box rules to one image's boxes; returns (boxes, labels, difficult, problems). ``kept``:
    a list to which the index of each box that stays is appended (for :func:`per_box_meta`).
    ``box_names``: what the problems call each box, as its file does (``object 3 [...]`` of a VOC XML,
    ``annotation 57 (bbox [...])`` of a COCO json); default ``box K [x1, y1, x2, y2]``.

    Rules (in order):
      1. a non-finite coordinate -> problem (bad input);
      2. a box that does not overlap the image at all -> problem ``box outside image`` (bad input);
      3. a box partly outside is clipped to [0, W] x [0, H] (counted as ``clipped_box``);
      4. a box whose (clipped) width or height is <= ``min_box_size_px`` is dropped
         (``degenerate_box``; inverted boxes, x2 < x1, fall here too) - the spec's Stage 2 rule.
    ``problems`` lists the bad-input findings; the caller raises or skips the file.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    difficult = np.zeros(len(labels), bool) if difficult is None else np.asarray(difficult, bool).reshape(-1)
    keep = []
    problems: list[str] = []
    out = boxes.copy()
    for k, b in enumerate(boxes):
        x1, y1, x2, y2 = b
        name = box_names[k] if box_names is not None else f"box {k} {[round(float(v), 2) for v in b]}"
        if not np.all(np.isfinite(b)):
            problems.append(f"{name} has a non-finite coordinate")
            continue
        lo_x, hi_x = min(x1, x2), max(x1, x2)
        lo_y, hi_y = min(y1, y2), max(y1, y2)
        if hi_x <= 0 or hi_y <= 0 or lo_x >= width or lo_y >= height:
            problems.append(f"{name} lies outside the {width}x{height} image")
            continue
        c = np.array([np.clip(x1, 0, width), np.clip(y1, 0, height),
                      np.clip(x2, 0, width), np.clip(y2, 0, height)])
        if not np.allclose(c, b):
            report.add(file, "clipped_box", f"{[round(float(v), 2) for v in b]} -> "
                                            f"{[round(float(v), 2) for v in c]}")
        if (c[2] - c[0]) <= min_box_size_px or (c[3] - c[1]) <= min_box_size_px:
            report.add(file, "degenerate_box", f"{[round(float(v), 2) for v in b]} "
                                               f"(w={c[2] - c[0]:.2f}, h={c[3] - c[1]:.2f})")
            continue
        out[k] = c
        keep.append(k)
    if kept is not None:
        kept.extend(keep)
    return out[keep].astype(np.float32), labels[keep], difficult[keep], problems


def to_jsonable(obj: Any) -> Any:
    """numpy scalars/arrays and Paths -> plain JSON types (for meta dictionaries)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj
