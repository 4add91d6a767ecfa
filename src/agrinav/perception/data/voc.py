"""Pascal VOC XML: the spec's three-stage pipeline (WeedDet "Data Pipeline").

Stage 1 - :func:`consolidate`: archives (zip/tar) or folders -> flat ``images/`` + ``annotations/``
matched by basename (``abc.jpg`` <-> ``abc.xml``); unmatched files are reported, not copied.

Stage 2 - :func:`read_voc` / :func:`parse_voc_xml`: coordinates are cast to float; boxes are cleaned by
:func:`agrinav.perception.data.sample.clean_boxes` (partly outside -> clipped to the image; width or
height <= 1 px -> dropped as degenerate; wholly outside -> bad input); images left with no valid box
are excluded (spec: "to prevent learning from negative-only samples"; ``ReadParams.keep_empty``
keeps them). Everything dropped is counted and listed in ``dataset.report``.

Bad input (a corrupt image, XML that does not parse or lacks a field, a box wholly outside the image,
an image whose size differs from the XML's, an unknown class name) raises :class:`DatasetError`
naming the file and the problem; with ``skip_bad=True`` the whole file is skipped instead and listed
in ``dataset.skipped`` as (file, reason) - a file with one bad record is not trusted for the rest.

Stage 3 (pairing, resizing to 600x1000 / 192 / 512 with boxes scaled) is
:class:`agrinav.perception.data.TorchDetectionDataset`.

Coordinates are taken as pixel-edge coordinates as written (no 1-based shift; Roboflow's exports are
0-based); :func:`write_voc` writes them back unchanged, so a round trip is exact.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shlex
import shutil
import tarfile
import tempfile
import zipfile
from pathlib import Path
from typing import Iterable, Sequence
from xml.etree import ElementTree as ET

import numpy as np

from agrinav.config import check

from .sample import (IMAGE_EXTENSIONS, DatasetError, DetectionDataset, DropReport, Sample, clean_boxes, collect_samples,
                     exif_turned, image_size, map_class, per_box_meta, to_jsonable, CLASS_NAMES)
from .tiles import written_meta

log = logging.getLogger("agrinav.perception.data.voc")

ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2", ".tar.xz", ".txz")


@dataclasses.dataclass
class ReadParams:
    """Stage-2 rules shared by the VOC, COCO and CWFID readers."""

    min_box_size_px: float = 1.0  # px; a box with width or height <= this is degenerate and dropped (spec)
    keep_empty: bool = False  # keep images with no valid box as negatives (spec: exclude them)
    check_images: bool = True  # read each image header while indexing (catches non-images early)

    def validate(self) -> None:
        check(self.min_box_size_px >= 0, "min_box_size_px", "must be >= 0")


# --------------------------------------------------------------------------------------------
# Stage 1: consolidate
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ConsolidateReport:
    """Result of :func:`consolidate`."""

    dst_dir: str
    matched: int = 0
    unmatched_images: list[str] = dataclasses.field(default_factory=list)
    unmatched_annotations: list[str] = dataclasses.field(default_factory=list)
    #: files left out of the pairs: byte-for-byte copies of a kept pair's image (and their XML), and files of a
    #: basename several folders share where no pair is clear (same basenames in different folders that do
    #: pair are all kept, the later ones with their folder as an id prefix: ``day2_IMG_0001``)
    duplicates: list[str] = dataclasses.field(default_factory=list)
    #: each written file -> where it came from (``ARCHIVE:member`` for a file of a zip/tar), so that a
    #: problem found in the written folder can name the file the user has
    origins: dict[str, str] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def is_archive(path: str | Path) -> bool:
    name = str(path).lower()
    return Path(path).is_file() and name.endswith(ARCHIVE_SUFFIXES)


def _extract(archive: Path, into: Path) -> None:
    """Extract a zip/tar archive refusing members that would land outside ``into``."""
    into = into.resolve()
    try:
        if archive.name.lower().endswith(".zip"):
            with zipfile.ZipFile(archive) as z:
                for m in z.infolist():
                    target = (into / m.filename).resolve()
                    if not str(target).startswith(str(into)):
                        raise DatasetError(archive, f"archive member {m.filename!r} escapes the target folder")
                z.extractall(into)
        else:
            with tarfile.open(archive) as t:
                t.extractall(into, filter="data")
    except DatasetError:
        raise
    except (zipfile.BadZipFile, tarfile.TarError, OSError, EOFError) as e:
        raise DatasetError(archive, f"cannot extract archive ({type(e).__name__}: {e})") from None


def _walk_files(root: Path) -> list[Path]:
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "__MACOSX")
        for f in sorted(filenames):
            if not f.startswith("."):
                out.append(Path(dirpath) / f)
    return out


def _closeness(image: Path, xml: Path) -> tuple[int, bool]:
    """How surely an image and an XML of one basename belong together: the depth of the folder they
    share (same folder deepest; ``set/images`` with ``set/annotations`` next), then whether their own
    folders have one name (``images/train`` with ``annotations/train``)."""
    a, b = image.parent.parts, xml.parent.parts
    n = 0
    while n < min(len(a), len(b)) and a[n] == b[n]:
        n += 1
    return n + (n == len(a) == len(b)), image.parent.name == xml.parent.name


def _same_bytes(a: Path, b: Path) -> bool:
    """Whether two files hold the same bytes (size first, then a SHA-256 of each)."""
    import hashlib

    if a.stat().st_size != b.stat().st_size:
        return False
    return hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()


#: folder names that say what a file is, not which set it belongs to: left out of a sample's folder prefix
_LAYOUT_FOLDERS = {"images", "jpegimages", "annotations", "img", "imgs", "xml", "labels"}


def _folder_key(image: Path, group: Sequence[Path], stem: str) -> str:
    """A sample id for a pair whose basename another pair shares: the image's folders below the folder
    all of ``group`` share, without layout names (``day2/IMG_0001.jpg`` -> ``day2_IMG_0001``)."""
    common = Path(os.path.commonpath([str(f.parent) for f in group]))
    parts = [d for d in image.parent.relative_to(common).parts if d.lower() not in _LAYOUT_FOLDERS]
    return "_".join(parts + [stem]) if parts else stem


def _index_pairs(files: Iterable[Path], duplicates: list[str] | None = None, name_of=str):
    """Group files by basename: returns (pairs {sample id: (image, xml)}, lone images, lone xmls).

    A basename that several images or several XMLs share (``day1/IMG_0001.jpg`` and
    ``day2/IMG_0001.jpg``, each beside its XML) is paired by folder: an image and an XML are a pair when
    each is the other's one closest file of that basename (:func:`_closeness`: the deepest folder they
    share, then folders of one name). Every such pair is kept; the first (by path) keeps the basename as
    its id, the others get their folders as a prefix (``day2_IMG_0001``). An image that is a byte-for-byte copy of a kept pair's image (the same photo in
    ``train/`` and ``valid/``) is not a new sample: its pair is left out. Every file left out is
    appended to ``duplicates``. Where no pair is clear (two images equally close to one XML), the files
    stay unpaired (lone): an XML is never put on another folder's image by its basename alone
    (``read_voc`` still pairs a lone XML through its ``<filename>``). ``name_of``: how the log names a
    file (an archive's file as its member, not its temporary copy)."""
    images: dict[str, list[Path]] = {}
    xmls: dict[str, list[Path]] = {}
    for f in files:
        suf = f.suffix.lower()
        table = images if suf in IMAGE_EXTENSIONS else xmls if suf == ".xml" else None
        if table is not None:
            table.setdefault(f.stem, []).append(f)
    pairs: dict[str, tuple[Path, Path]] = {}
    lone_images, lone_xmls, left_out = [], [], []
    shared: dict[str, tuple[list, list]] = {}
    for k in sorted(set(images) | set(xmls)):
        ims, xs = images.get(k, []), xmls.get(k, [])
        if len(ims) <= 1 and len(xs) <= 1:
            if ims and xs:
                pairs[k] = (ims[0], xs[0])
            else:
                lone_images += ims
                lone_xmls += xs
        else:
            shared[k] = (ims, xs)
    for k, (ims, xs) in shared.items():  # after the plain pairs, so that a prefixed id never takes a basename
        score = {(i, x): _closeness(i, x) for i in ims for x in xs}

        def closest(f, others, pair):  # the one file of `others` closest to f, or None when two tie
            ranked = sorted(((score[pair(f, o)], o) for o in others), key=lambda t: t[0], reverse=True)
            return ranked[0][1] if ranked and (len(ranked) == 1 or ranked[1][0] < ranked[0][0]) else None

        # an image and an XML that are each other's one closest file of the basename
        clear = sorted(((i, x) for i in ims if (x := closest(i, xs, lambda a, b: (a, b))) is not None
                        and closest(x, ims, lambda a, b: (b, a)) == i), key=str)
        if not clear:  # no folder settles it: unpaired here (read_voc still pairs an XML by its <filename>)
            lone_images += ims
            lone_xmls += xs
            continue
        kept: list[tuple[Path, Path]] = []
        for c in clear:
            if any(_same_bytes(c[0], o[0]) for o in kept):
                continue  # a copy of a kept image: the same sample again
            kept.append(c)
            key = k if not kept[1:] else _folder_key(c[0], ims + xs, k)
            n = 1
            while key in pairs:
                n += 1
                key = f"{_folder_key(c[0], ims + xs, k)}_{n}"
            pairs[key] = c
        used = {f for c in kept for f in c}
        left_out += [f for f in ims + xs if f not in used]
    for f in left_out:
        log.warning("basename %s is shared by several files: %s left out", f.stem, name_of(f))
        if duplicates is not None:
            duplicates.append(str(f))
    return pairs, lone_images, lone_xmls


def consolidate(src_paths: str | Path | Iterable[str | Path], dst_dir: str | Path,
                link: bool = False) -> ConsolidateReport:
    """Stage 1: archives or folders -> ``dst_dir/images`` + ``dst_dir/annotations`` by basename.

    Each source may be a folder (searched recursively) or a zip/tar archive (extracted to a
    temporary folder first). An image and an XML with the same basename form a pair; everything
    unpaired is listed in the returned report (also written to ``dst_dir/consolidate_report.json``).
    ``link=True`` symlinks instead of copying (folders only).
    """
    if isinstance(src_paths, (str, Path)):
        src_paths = [src_paths]
    dst = Path(dst_dir)
    report = ConsolidateReport(dst_dir=str(dst))
    files: list[Path] = []
    archives: list[tuple[Path, Path]] = []  # (extracted into, archive)

    def origin(f: Path) -> str:  # a file as the user knows it: an archive member as ARCHIVE:member
        for into, arc in archives:
            if f.is_relative_to(into):
                return f"{arc}:{f.relative_to(into).as_posix()}"
        return str(f)

    with tempfile.TemporaryDirectory(prefix="agrinav_voc_") as tmp:
        for i, src in enumerate(src_paths):
            src = Path(src)
            if is_archive(src):
                into = Path(tmp) / f"{i:03d}"
                into.mkdir()
                _extract(src, into)
                archives.append((into, src))
                files += _walk_files(into)
            elif src.is_dir():
                files += _walk_files(src)
            else:
                raise DatasetError(src, "not a folder or a zip/tar archive")
        pairs, lone_img, lone_xml = _index_pairs(files, report.duplicates, name_of=origin)
        (dst / "images").mkdir(parents=True, exist_ok=True)
        (dst / "annotations").mkdir(parents=True, exist_ok=True)
        for key, (img, xml) in pairs.items():
            for f, sub in ((img, "images"), (xml, "annotations")):
                target = dst / sub / f"{key}{f.suffix}"  # the sample id: two folders' IMG_0001 stay apart
                if target.exists() or target.is_symlink():
                    target.unlink()
                if link and not str(f).startswith(tmp):
                    target.symlink_to(f.resolve())
                else:
                    shutil.copy2(f, target)
                report.origins[str(target)] = origin(f)
        report.matched = len(pairs)
        report.unmatched_images = [origin(p) for p in lone_img]
        report.unmatched_annotations = [origin(p) for p in lone_xml]
        report.duplicates[:] = [origin(Path(p)) for p in report.duplicates]
    if report.unmatched_images or report.unmatched_annotations:
        log.warning("consolidate: %d pairs, %d images without XML, %d XML without image",
                    report.matched, len(report.unmatched_images), len(report.unmatched_annotations))
    (dst / "consolidate_report.json").write_text(json.dumps(report.to_dict(), indent=1))
    return report


# --------------------------------------------------------------------------------------------
# Stage 2: parse
# --------------------------------------------------------------------------------------------


def _text(el: ET.Element, tag: str, file: Path, required: bool = True) -> str | None:
    child = el.find(tag)
    if child is None or child.text is None or not child.text.strip():
        if required:
            raise DatasetError(file, f"missing field <{tag}> in <{el.tag}>")
        return None
    return child.text.strip()


def _number(el: ET.Element, tag: str, file: Path) -> float:
    s = _text(el, tag, file)
    try:
        return float(s)
    except ValueError:
        raise DatasetError(file, f"field <{tag}> in <{el.tag}> is not a number: {s!r}") from None


@dataclasses.dataclass
class VocRecord:
    """Raw contents of one VOC XML file (before box cleaning)."""

    filename: str | None
    width: int | None
    height: int | None
    names: list[str]
    boxes: np.ndarray  # (K, 4) float64 as written
    meta: dict
    difficult: np.ndarray | None = None  # (K,) bool, <difficult>1</difficult>; None = none difficult


def parse_voc_xml(xml_path: str | Path) -> VocRecord:
    """Parse one VOC XML file; DatasetError naming the file if it is malformed or lacks a field."""
    p = Path(xml_path)
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise DatasetError(p, f"XML does not parse ({e})") from None
    except OSError as e:
        raise DatasetError(p, f"cannot read ({e})") from None
    if root.tag != "annotation":
        raise DatasetError(p, f"root element is <{root.tag}>, expected <annotation>")
    filename = _text(root, "filename", p, required=False)
    width = height = None
    size = root.find("size")
    if size is not None:
        w = _text(size, "width", p, required=False)
        h = _text(size, "height", p, required=False)
        try:
            width = int(float(w)) if w else None
            height = int(float(h)) if h else None
        except ValueError:
            raise DatasetError(p, f"<size> is not numeric: width={w!r} height={h!r}") from None
        if not width or not height:
            width = height = None
    names, boxes, difficult = [], [], []
    for k, obj in enumerate(root.findall("object")):
        name = _text(obj, "name", p)
        bb = obj.find("bndbox")
        if bb is None:
            raise DatasetError(p, f"object {k} ({name!r}) has no <bndbox>")
        boxes.append([_number(bb, t, p) for t in ("xmin", "ymin", "xmax", "ymax")])
        names.append(name)
        difficult.append(_flag(obj, "difficult", k, p))
    meta: dict = {}
    m = root.find("agrinav_meta")
    if m is not None and m.text:
        try:
            meta = json.loads(m.text)
        except json.JSONDecodeError:
            log.warning("%s: <agrinav_meta> is not JSON; ignored", p)
    return VocRecord(filename, width, height, names, np.asarray(boxes, dtype=np.float64).reshape(-1, 4), meta,
                     np.asarray(difficult, bool))


def _flag(obj, tag: str, k: int, p: Path) -> bool:
    """A VOC 0/1 object flag (``difficult``); absent or empty = 0; anything else is bad input."""
    e = obj.find(tag)
    t = (e.text or "").strip() if e is not None else ""
    if t in ("", "0", "false", "False"):
        return False
    if t in ("1", "true", "True"):
        return True
    raise DatasetError(p, f"object {k}: <{tag}> is {t!r}, expected 0 or 1")


def _find_pairs(root: Path, duplicates: list[str]) -> tuple[dict[str, tuple[Path, Path]], list[Path], list[Path]]:
    if (root / "annotations").is_dir() and (root / "images").is_dir():
        files = _walk_files(root / "images") + _walk_files(root / "annotations")
    elif (root / "Annotations").is_dir() and (root / "JPEGImages").is_dir():  # VOC devkit layout
        files = _walk_files(root / "JPEGImages") + _walk_files(root / "Annotations")
    else:
        files = _walk_files(root)
    return _index_pairs(files, duplicates)


def read_voc(root: str | Path, class_map: dict[str, int | None] | None = None, skip_bad: bool = False,
             params: ReadParams | None = None, name: str | None = None) -> DetectionDataset:
    """Read a VOC folder (consolidated ``images/`` + ``annotations/``, devkit layout, or a folder of
    mixed image/XML files matched by basename) or a zip/tar archive (consolidated to a temporary
    folder that lives until the process exits).

    Returns a :class:`DetectionDataset` with ``report`` (drops, clips, exclusions, unmatched files)
    and ``skipped`` (bad files skipped with ``skip_bad=True``). Raises :class:`DatasetError` for bad
    input without ``skip_bad``, and always for an empty result.
    """
    params = params or ReadParams()
    params.validate()
    root = Path(root)
    if is_archive(root):
        tmp = Path(tempfile.mkdtemp(prefix="agrinav_voc_"))
        import atexit

        atexit.register(shutil.rmtree, tmp, True)
        crep = consolidate([root], tmp)
        src_name = root.name
        root = tmp
    elif root.is_dir():
        src_name = root.name
        crep = None
    else:
        raise DatasetError(root, "no such VOC folder or archive")
    duplicates: list[str] = []
    pairs, lone_img, lone_xml = _find_pairs(root, duplicates)
    report = DropReport()
    for f in duplicates:
        report.add(f, "duplicate_basename", "basename shared by several files; not paired with another folder's file")
    if crep is not None:  # what consolidating the archive left out
        for f in crep.unmatched_images:
            report.add(f, "unmatched_image", "no XML with the same basename (in the archive)")
        for f in crep.unmatched_annotations:
            report.add(f, "unmatched_annotation", "no image with the same basename (in the archive)")
        for f in crep.duplicates:
            report.add(f, "duplicate_basename", "a copy of a kept image, or a basename several of the archive's "
                                                "folders share with no clear pair; left out")
    skipped: list[tuple[str, str]] = []
    claimed: set[Path] = set()
    for f in lone_xml:
        # the XML's <filename> may still name an image in the folder
        try:
            rec = parse_voc_xml(f)
        except DatasetError:
            rec = None
        cands = ([f.parent / rec.filename, f.parent.parent / "images" / rec.filename]
                 if rec and rec.filename else [])
        found = next((c for c in cands if c.is_file()), None)
        # two folders' XMLs of one basename, each naming its own image, are two samples: the second is
        # keyed by its image's basename instead of overwriting the first
        paired = found is not None and found not in {p[0] for p in pairs.values()}
        key = next((k for k in (f.stem, found.stem) if k not in pairs), None) if paired else None
        if key is not None:
            pairs[key] = (found, f)
            claimed.add(found)
        elif paired:
            report.add(f, "duplicate_basename", f"its image {found.name}'s basename is another sample's")
        else:
            report.add(f, "unmatched_annotation", "no image with the same basename")
    for f in lone_img:
        if f not in claimed:
            report.add(f, "unmatched_image", "no XML with the same basename")
    origins = crep.origins if crep is not None else {}
    try:
        samples, skipped_here = collect_samples(
            sorted(pairs), lambda stem: _voc_sample(stem, *pairs[stem], class_map, params, report,
                                                    xml_name=origins.get(str(pairs[stem][1]))),
            skip_bad, report, log)
    except DatasetError as e:  # an archive's file is named as the member it is, not its temporary copy
        raise DatasetError(origins.get(e.file, e.file), e.problem) from None
    if origins:
        for smp in samples:  # so that a problem found when the pixels are decoded names the member too
            if str(smp.path) in origins:
                smp.meta["archive_member"] = origins[str(smp.path)]
        skipped_here = [(origins.get(f, f), why) for f, why in skipped_here]
        report.entries[:] = [(origins.get(f, f), r, d) for f, r, d in report.entries]
    skipped.extend(skipped_here)
    if not samples:
        raise DatasetError(root, f"no usable samples ({len(pairs)} image/XML pairs; {report.summary()})")
    if report.counts:
        log.info("%s: %d samples; %s", src_name, len(samples), report.summary())
    return DetectionDataset(samples, name=name or f"voc:{src_name}", class_names=CLASS_NAMES,
                            skipped=skipped, report=report)


def _voc_sample(stem: str, img_path: Path, xml_path: Path, class_map, params: ReadParams,
                report: DropReport, xml_name: str | None = None) -> Sample | None:
    """``xml_name``: how a message names the XML (its archive member; default its file name)."""
    rec = parse_voc_xml(xml_path)
    width, height = rec.width, rec.height
    if params.check_images or width is None:
        iw, ih = image_size(img_path)
        if width is None:
            report.add(xml_path, "size_from_image", f"{iw}x{ih}")
            width, height = iw, ih
        elif (iw, ih) != (width, height) and not ((ih, iw) == (width, height) and exif_turned(img_path)):
            # swapped sides pass only where the EXIF orientation turns the photo (the labeller saw it turned)
            raise DatasetError(img_path, f"image is {iw}x{ih} px but {xml_name or xml_path.name} says "
                                         f"{width}x{height}")
    labels = []
    keep: list[int] = []
    for k, n in enumerate(rec.names):
        known, lab = map_class(n, class_map)
        if not known:
            raise DatasetError(xml_path, f"unknown class name {n!r} (object {k}); map it (--class-map "
                                         f"{shlex.quote(n + '=rice')} or =weed / =ignore, or data.class_map in a "
                                         f"train config) or "
                                         f"skip such images with --skip-bad")
        if lab is None:
            report.add(xml_path, "ignored_class", n)
            continue
        if lab not in CLASS_NAMES:
            raise DatasetError(xml_path, f"class {n!r} maps to label {lab}, not one of {sorted(CLASS_NAMES)}")
        labels.append(lab)
        keep.append(k)
    clean: list[int] = []
    boxes, labels, difficult, problems = clean_boxes(rec.boxes[keep], np.asarray(labels, np.int64), width, height,
                                                     xml_path, report, params.min_box_size_px,
                                                     difficult=rec.difficult[keep], kept=clean,
                                                     box_names=[f"object {k} {[round(float(v), 2) for v in rec.boxes[k]]}"
                                                                for k in keep])
    if problems:
        raise DatasetError(xml_path, "; ".join(problems))
    if len(boxes) == 0 and not params.keep_empty:
        report.add(xml_path, "no_valid_box", "image excluded")
        return None
    meta = per_box_meta({"source": "voc", "annotation": str(xml_path), **rec.meta}, len(rec.names), len(boxes),
                        kept=[keep[i] for i in clean])
    return Sample(image_id=stem, path=img_path, image=None, width=int(width), height=int(height),
                  boxes=boxes, labels=labels, meta=meta, difficult=difficult)


# --------------------------------------------------------------------------------------------
# write
# --------------------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return f"{float(v):.2f}".rstrip("0").rstrip(".")


def write_voc(dataset: DetectionDataset, dst_dir: str | Path, image_format: str = "png") -> Path:
    """Write ``dst_dir/images/<id>.<ext>`` + ``dst_dir/annotations/<id>.xml`` (consolidated layout).

    In-memory images and tiles (``tiles:`` specs) are encoded as ``image_format`` (png or jpg); file-backed
    images are copied.
    Box coordinates are written as floats with up to two decimals; ``meta`` goes into an
    ``<agrinav_meta>`` JSON element that other VOC readers ignore.
    """
    from PIL import Image

    dst = Path(dst_dir)
    (dst / "images").mkdir(parents=True, exist_ok=True)
    (dst / "annotations").mkdir(parents=True, exist_ok=True)
    names = dataset.class_names
    for i, s in enumerate(dataset.samples):
        if s.image is not None or s.window is not None:  # in memory, or a tile: its own pixels
            fname = f"{s.image_id}.{image_format}"
            Image.fromarray(dataset.load_image(i)).save(dst / "images" / fname)
        else:
            fname = f"{s.image_id}{Path(s.path).suffix}"
            shutil.copy2(s.path, dst / "images" / fname)
        root = ET.Element("annotation")
        ET.SubElement(root, "folder").text = "images"
        ET.SubElement(root, "filename").text = fname
        size = ET.SubElement(root, "size")
        ET.SubElement(size, "width").text = str(s.width)
        ET.SubElement(size, "height").text = str(s.height)
        ET.SubElement(size, "depth").text = "3"
        ET.SubElement(root, "segmented").text = "0"
        trunc = s.meta.get("box_truncation")
        if trunc is not None and len(trunc) != len(s.boxes):
            trunc = None  # not this sample's boxes any more
        for k, (b, lab, hard) in enumerate(zip(s.boxes, s.labels, s.difficult)):
            o = ET.SubElement(root, "object")
            ET.SubElement(o, "name").text = names.get(int(lab), str(int(lab)))
            ET.SubElement(o, "pose").text = "Unspecified"
            truncated = trunc is not None and float(trunc[k]) > 0.0
            ET.SubElement(o, "truncated").text = "1" if truncated else "0"
            ET.SubElement(o, "difficult").text = "1" if hard else "0"
            bb = ET.SubElement(o, "bndbox")
            for tag, v in zip(("xmin", "ymin", "xmax", "ymax"), b):
                ET.SubElement(bb, tag).text = _fmt(v)
        meta = written_meta({k: v for k, v in s.meta.items() if k not in ("annotation",)})
        if meta:
            ET.SubElement(root, "agrinav_meta").text = json.dumps(to_jsonable(meta))
        ET.indent(root)
        ET.ElementTree(root).write(dst / "annotations" / f"{s.image_id}.xml", encoding="utf-8",
                                   xml_declaration=True)
    return dst


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python -m agrinav.perception.data consolidate SRC [SRC ...] --out DST``: Stage 1, then a Stage-2 check."""
    import argparse

    prog = prog or "python -m agrinav.perception.data consolidate"
    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Stage 1 of the spec's VOC pipeline: gather the images and Pascal VOC XML files of folders\n"
                    "(searched recursively) and zip/tar archives into OUT/images/ + OUT/annotations/, an image\n"
                    "and an XML with the same basename forming a pair (the same basename in several folders:\n"
                    "paired by folder, the later pairs named with their folder, e.g. day2_IMG_0001). Unpaired\n"
                    "files and copies of a kept image are left out and listed in OUT/consolidate_report.json.\n"
                    "Then stage 2 reads the result\n"
                    "(boxes checked, degenerate ones dropped) and writes what it kept and dropped to\n"
                    "OUT/read_report.json.",
        epilog=f"Example: {prog} export1.zip labels_day2/ --out /data/rice; then {prog.rsplit(' ', 1)[0]} "
               f"split voc:/data/rice --out /data/rice_split")
    ap.add_argument("src", nargs="+", help="folders or zip/tar archives (e.g. Roboflow or CVAT VOC exports)")
    ap.add_argument("--out", required=True, help="destination folder (gets images/ and annotations/)")
    ap.add_argument("--link", action="store_true",
                    help="symlink the files of folder sources instead of copying them (archives are always "
                         "extracted and copied)")
    ap.add_argument("--skip-bad", action="store_true",
                    help="in the stage-2 check, skip bad files (counted and listed in read_report.json) instead "
                         "of stopping at the first")
    ap.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                    help="in the stage-2 check, map an unknown class name to rice, weed or ignore (repeatable; "
                         "the files are copied as they are)")
    a = ap.parse_args(argv)
    from .sample import parse_class_map

    class_map = parse_class_map(a.class_map, "--class-map") or None
    rep = consolidate(a.src, a.out, link=a.link)
    print(f"stage 1: {rep.matched} pairs; {len(rep.unmatched_images)} images without XML, "
          f"{len(rep.unmatched_annotations)} XML without image, {len(rep.duplicates)} duplicate basenames "
          f"(details: {Path(a.out) / 'consolidate_report.json'})")
    try:
        ds = read_voc(a.out, skip_bad=a.skip_bad, class_map=class_map)
    except DatasetError as e:  # stage 1's folder stays; the caller prints the error (exit 2)
        raise DatasetError(e.file, f"{e.problem} (stage 2 check of {a.out}; stage 1 wrote it)") from None
    (Path(a.out) / "read_report.json").write_text(json.dumps(
        {"samples": len(ds), "skipped": ds.skipped, **ds.report.to_dict()}, indent=1))
    print(f"stage 2: {len(ds)} samples; {ds.report.summary()}; {len(ds.skipped)} bad files skipped "
          f"(details: {Path(a.out) / 'read_report.json'})")
    return 0
