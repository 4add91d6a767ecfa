"""COCO JSON import/export (categories 1 rice, 2 weed), WeedCOCO agricultural context kept in meta.

COCO boxes are ``bbox = [x, y, w, h]`` with (x, y) the top-left corner in pixel-edge coordinates;
internally ``[x1, y1, x2, y2] = [x, y, x + w, y + h]`` (no +1/-1), ``area = w * h``.

WeedCOCO (Weed-AI) adds a top-level ``agcontexts`` list referenced by ``image["agcontext_id"]``
(``crop_type``, ``bbch_growth_range``, ``camera_height`` in mm, ``camera_angle`` in degrees,
``lighting``, ...) and names categories ``"crop: <species>"`` / ``"weed: <species>"``. On reading,
the context goes into ``Sample.meta`` as ``crop``, ``growth_stage``, ``camera_height_m``,
``camera_angle_deg``, ``lighting`` plus the raw ``agcontext``; :func:`write_coco` writes the reverse
(one agcontext per distinct combination) and the full meta in ``image["agrinav_meta"]``.
"""

from __future__ import annotations

import json
import logging
import shlex
import shutil
from pathlib import Path

import numpy as np

from .sample import (CLASS_NAMES, DatasetError, DetectionDataset, DropReport, Sample, clean_boxes, collect_samples,
                     exif_turned, image_size, map_class, per_box_meta, to_jsonable)
from .tiles import written_meta
from .voc import ReadParams

log = logging.getLogger("agrinav.perception.data.coco")

CATEGORIES = [{"id": label, "name": name, "supercategory": "plant"} for label, name in sorted(CLASS_NAMES.items())]
_JSON_NAMES = ("annotations.json", "_annotations.coco.json", "instances.json", "coco.json")


def find_coco_json(path: str | Path) -> Path:
    """A COCO json file, or a folder holding annotations.json (or Roboflow's _annotations.coco.json, or
    the only json there), or else the only json of its ``annotations/`` folder (CVAT's
    ``annotations/instances_default.json``, COCO's own ``annotations/instances_val2017.json``)."""
    from .voc import is_archive

    p = Path(path)
    if p.is_file():
        if is_archive(p):
            raise DatasetError(p, "a zip/tar archive: unpack it and name the json or its folder (coco: reads "
                                  "those; archives are read as voc: only)")
        return p
    if p.is_dir():
        for n in _JSON_NAMES:
            if (p / n).is_file():
                return p / n
        js = sorted(p.glob("*.json"))
        if len(js) == 1:
            return js[0]
        inner = sorted((p / "annotations").glob("*.json")) if (p / "annotations").is_dir() and not js else []
        if len(inner) == 1:
            return inner[0]
        if len(js) > 1 or len(inner) > 1:
            raise DatasetError(p, f"several json files ({', '.join(f.name for f in (js or inner)[:4])}"
                                  f"{', ...' if len(js or inner) > 4 else ''}): name the COCO file (coco:FILE)")
        raise DatasetError(p, f"no COCO annotation file ({' / '.join(_JSON_NAMES)}, or one json in it or in its "
                              f"annotations/) in this folder")
    raise DatasetError(p, "no such COCO file or folder")


def _agcontext_meta(ag: dict) -> dict:
    meta: dict = {"agcontext": ag}
    if ag.get("crop_type") is not None:
        meta["crop"] = ag["crop_type"]
    if ag.get("bbch_growth_range") not in (None, "na"):
        meta["growth_stage"] = ag["bbch_growth_range"]
    h = ag.get("camera_height")
    if isinstance(h, (int, float)):
        meta["camera_height_m"] = float(h) / 1000.0  # WeedCOCO: millimetres
    a = ag.get("camera_angle")
    if isinstance(a, (int, float)):
        meta["camera_angle_deg"] = float(a)
    if ag.get("lighting") is not None:
        meta["lighting"] = ag["lighting"]
    return meta


def _whole_pixels(v) -> bool:
    """A COCO width / height: a whole, non-negative number of pixels (1e5 at most), not a bool or string."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    return 0 <= v <= 100_000 and float(v).is_integer()


def _resolve_image(base: Path, file_name: str, json_name: str = "") -> Path | None:
    """The image file of an entry: beside the json or in its images/; for a json inside an
    ``annotations/`` folder also the layouts around it (CVAT: ``../images/``; COCO's own: ``../val2017/``
    beside ``annotations/instances_val2017.json``)."""
    cands = [base / file_name, base / "images" / file_name, base / "images" / Path(file_name).name,
             base / Path(file_name).name]
    if base.name.lower() == "annotations":
        up = base.parent
        cands += [up / "images" / file_name, up / file_name]
        stem = Path(json_name).stem
        if stem.startswith("instances_"):
            cands.append(up / stem[len("instances_"):] / file_name)
    for c in cands:
        if c.is_file():
            return c
    return None


def read_coco(path: str | Path, class_map: dict[str, int | None] | None = None, skip_bad: bool = False,
              params: ReadParams | None = None, name: str | None = None) -> DetectionDataset:
    """Read a COCO / WeedCOCO detection json (images relative to the json's folder or its images/).

    Box rules as for VOC (:func:`agrinav.perception.data.sample.clean_boxes`); images with no valid
    box are excluded unless ``params.keep_empty``; category names map by the default class mapping
    or ``class_map`` (an unknown name used by an annotation is bad input); crowd annotations are
    read as difficult boxes (``crowd_difficult``: ignored in evaluation and training). Bad input raises DatasetError naming the json/image file, or with
    ``skip_bad=True`` skips that image (listed in ``dataset.skipped``).
    """
    params = params or ReadParams()
    params.validate()
    jpath = find_coco_json(path)
    base = jpath.parent
    try:
        data = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(jpath, f"not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise DatasetError(jpath, f"top level is a {type(data).__name__}, not a COCO object with "
                                  f"'images', 'annotations' and 'categories'")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise DatasetError(jpath, f"missing or non-list top-level field {key!r}")
    report = DropReport()
    skipped: list[tuple[str, str]] = []

    cat_label: dict[int, tuple[bool, int | None, str]] = {}
    for c in data["categories"]:
        if not isinstance(c, dict) or "id" not in c or "name" not in c:
            raise DatasetError(jpath, f"category without id/name: {c!r}"[:300])
        known, lab = map_class(str(c["name"]), class_map)
        try:
            cid = int(c["id"])
            if isinstance(c["id"], bool) or float(c["id"]) != cid:  # 1.5 would otherwise read as category 1
                raise ValueError
        except (TypeError, ValueError, OverflowError):
            raise DatasetError(jpath, f"category {c['name']!r} has a non-integer id {c['id']!r}") from None
        if cid in cat_label and cat_label[cid][2] != str(c["name"]):  # the later one would relabel every box
            raise DatasetError(jpath, f"category id {cid} is given twice, as {cat_label[cid][2]!r} and "
                                      f"{str(c['name'])!r}")
        cat_label[cid] = (known, lab, str(c["name"]))
    if not isinstance(data.get("agcontexts", []), list):
        raise DatasetError(jpath, f"'agcontexts' must be a list, got {type(data['agcontexts']).__name__}")
    agcontexts = {a.get("id"): a for a in data.get("agcontexts", []) if isinstance(a, dict)}

    for k, im in enumerate(data["images"]):
        if not isinstance(im, dict):
            raise DatasetError(jpath, f"images[{k}] is not an object: {im!r}"[:300])
        if not isinstance(im.get("id"), (int, str)) or isinstance(im.get("id"), bool):
            raise DatasetError(jpath, f"images[{k}] has no integer or string id: {im.get('id')!r}"[:300])
    by_image: dict = {}
    ann_ids: dict = {}
    for k, a in enumerate(data["annotations"]):
        if not isinstance(a, dict) or "image_id" not in a:
            raise DatasetError(jpath, f"annotation {k} has no image_id")
        aid = a.get("id")
        if isinstance(aid, (int, str)) and not isinstance(aid, bool):
            if ann_ids.get(aid) == a:  # the same annotation twice: one plant would count as two
                raise DatasetError(jpath, f"annotation id {aid!r} is given twice with the same box (annotation {k})")
            ann_ids[aid] = a  # a reused id with another box: the reader does not use ids
        if not isinstance(a["image_id"], (int, str)) or isinstance(a["image_id"], bool):
            raise DatasetError(jpath, f"annotation {k}: image_id is not an integer or string: {a['image_id']!r}"[:300])
        by_image.setdefault(a["image_id"], []).append(a)
    image_ids: set = set()
    as_text: dict = {}
    for k, im in enumerate(data["images"]):
        if im["id"] in image_ids:  # COCO ids are unique: a repeat would merge two images' boxes
            raise DatasetError(jpath, f"images[{k}]: image id {im['id']!r} is used by an earlier image too")
        if str(im["id"]) in as_text:  # 1 and "1": two images to COCO, one name to every report and metric here
            raise DatasetError(jpath, f"images[{k}]: image id {im['id']!r} reads as {as_text[str(im['id'])]!r} of an "
                                      f"earlier image once written as text; give them ids that differ as text")
        image_ids.add(im["id"])
        as_text[str(im["id"])] = im["id"]
    for iid in sorted((set(by_image) - image_ids), key=str):
        # an annotation of an image the file does not list cannot be used: counted and listed, never silent
        for a in by_image[iid]:
            report.add(jpath, "unmatched_annotation", f"annotation {a.get('id')!r}: image_id {iid!r} is not in 'images'")
        log.warning("%s: %d annotation(s) name image_id %r, which 'images' does not list: dropped",
                    jpath, len(by_image[iid]), iid)

    stems = [Path(str(im.get("file_name", ""))).stem for im in data["images"]]
    unique_stems = len(set(stems)) == len(stems)
    samples, skipped_here = collect_samples(
        data["images"],
        lambda im: _coco_sample(im, by_image.get(im.get("id"), []), jpath, base, cat_label, agcontexts,
                                class_map, params, report, unique_stems),
        skip_bad, report, log)
    skipped.extend(skipped_here)
    if not samples:
        raise DatasetError(jpath, f"no usable samples ({len(data['images'])} images; {report.summary()})")
    return DetectionDataset(samples, name=name or f"coco:{jpath.parent.name}/{jpath.name}",
                            class_names=CLASS_NAMES, skipped=skipped, report=report)


def _coco_sample(im: dict, anns: list, jpath: Path, base: Path, cat_label, agcontexts, class_map,
                 params: ReadParams, report: DropReport, unique_stems: bool) -> Sample | None:
    if "file_name" not in im:  # the entry is an object with an id (read_coco checked)
        raise DatasetError(jpath, f"image entry without 'file_name': {im!r}"[:300])
    fname = str(im["file_name"])
    img_path = _resolve_image(base, fname, jpath.name)
    if img_path is None:
        raise DatasetError(base / fname, "image file not found")
    width, height = im.get("width"), im.get("height")
    for key, v in (("width", width), ("height", height)):
        if v is not None and not _whole_pixels(v):
            raise DatasetError(jpath, f"image {fname}: {key} is not a non-negative whole number: {v!r}"[:300])
    if params.check_images or not width or not height:
        iw, ih = image_size(img_path)
        if not width or not height:
            report.add(img_path, "size_from_image", f"{iw}x{ih}")
            width, height = iw, ih
        elif (iw, ih) != (int(width), int(height)) and not ((ih, iw) == (int(width), int(height))
                                                             and exif_turned(img_path)):
            raise DatasetError(img_path, f"image is {iw}x{ih} px but {jpath.name} says {width}x{height}")
    width, height = int(width), int(height)
    boxes, labels, crowd, src = [], [], [], []
    for k, a in enumerate(anns):
        cid = a.get("category_id")
        if cid not in cat_label:
            raise DatasetError(jpath, f"annotation {a.get('id')} of {fname} has unknown category_id {cid!r}")
        known, lab, cname = cat_label[cid]
        if not known:
            raise DatasetError(jpath, f"unknown class name {cname!r} (category {cid}) used by {fname}; "
                                      f"map it (--class-map {shlex.quote(cname + '=rice')} or =weed / =ignore, or data.class_map "
                                      f"in a train config) or skip such images with --skip-bad")
        if lab is None:
            report.add(img_path, "ignored_class", cname)
            continue
        if lab not in CLASS_NAMES:
            raise DatasetError(jpath, f"class {cname!r} maps to label {lab}, not one of {sorted(CLASS_NAMES)}")
        bb = a.get("bbox")
        if not isinstance(bb, (list, tuple)) or len(bb) != 4:
            raise DatasetError(jpath, f"annotation {a.get('id')} of {fname} has no valid bbox: {bb!r}")
        try:
            x, y, w, h = (float(v) for v in bb)
        except (TypeError, ValueError):
            raise DatasetError(jpath, f"annotation {a.get('id')} of {fname}: bbox not numeric {bb!r}") from None
        boxes.append([x, y, x + w, y + h])
        labels.append(lab)
        src.append(k)
        flag = a.get("iscrowd", 0)
        if flag not in (0, 1, None):  # the string "0" would otherwise read as a crowd
            raise DatasetError(jpath, f"annotation {a.get('id')} of {fname}: iscrowd must be 0 or 1, got {flag!r}")
        crowd.append(flag == 1)
    boxes_a, labels_a, difficult_a, problems = clean_boxes(np.asarray(boxes, np.float64).reshape(-1, 4),
                                                           np.asarray(labels, np.int64), width, height, img_path,
                                                           report, params.min_box_size_px,
                                                           difficult=np.asarray(crowd, bool), kept=(clean := []),
                                                           box_names=[f"annotation {anns[k].get('id')!r} (bbox "
                                                                      f"{list(anns[k]['bbox'])}, x y w h)" for k in src])
    if problems:  # the json holds the bad box: named with the annotation's id, for the image it is on
        raise DatasetError(jpath, f"image {fname}: " + "; ".join(problems))
    for _ in range(int(difficult_a.sum())):
        report.add(img_path, "crowd_difficult", "iscrowd annotation kept as a difficult box")
    if len(boxes_a) == 0 and not params.keep_empty:
        report.add(img_path, "no_valid_box", "image excluded")
        return None
    meta: dict = {"source": "coco"}
    ag = agcontexts.get(im.get("agcontext_id"))
    if ag is not None:
        meta.update(_agcontext_meta(ag))
    if isinstance(im.get("agrinav_meta"), dict):
        meta.update(im["agrinav_meta"])
    meta = per_box_meta(meta, len(anns), len(boxes_a), kept=[src[i] for i in clean])
    image_id = im.get("agrinav_image_id") or (Path(fname).stem if unique_stems else str(im["id"]))
    return Sample(image_id=str(image_id), path=img_path, image=None, width=width, height=height,
                  boxes=boxes_a, labels=labels_a, meta=meta, difficult=difficult_a)


def _agcontext_of(meta: dict) -> dict:
    h = meta.get("camera_height_m")
    return {
        "crop_type": meta.get("crop", "other"),
        "bbch_growth_range": meta.get("growth_stage", "na"),
        "camera_height": int(round(float(h) * 1000)) if isinstance(h, (int, float)) else None,
        "camera_angle": meta.get("camera_angle_deg"),
        "lighting": meta.get("lighting"),
    }


def write_coco(dataset: DetectionDataset, path: str | Path, copy_images: bool = True,
               image_format: str = "png", images_dir: str = "images", write_images: bool = True) -> Path:
    """Write ``path`` (a .json file) with images under ``path.parent/images_dir``.

    In-memory images and tiles (``tiles:`` specs) are written (as ``image_format``); file-backed images are copied when
    ``copy_images`` else referenced by a path relative to the json's folder. ``write_images=False``
    writes the annotations only (in-memory images keep their would-be file names, file-backed ones are
    referenced): enough for pycocotools' evaluation, which reads no pixel. Image ids are 1, 2, ... in the
    dataset's order.
    """
    from PIL import Image

    jpath = Path(path)
    if jpath.suffix.lower() != ".json":
        jpath = jpath / "annotations.json"
    jpath.parent.mkdir(parents=True, exist_ok=True)
    idir = jpath.parent / images_dir
    images, annotations = [], []
    contexts: dict[str, int] = {}
    agcontexts = []
    ann_id = 1
    for i, s in enumerate(dataset.samples, start=1):
        if s.image is not None or s.window is not None:  # in memory, or a tile: its own pixels
            fname = f"{images_dir}/{s.image_id}.{image_format}"
            if write_images:
                idir.mkdir(parents=True, exist_ok=True)
                Image.fromarray(dataset.load_image(i - 1)).save(jpath.parent / fname)
        elif copy_images and write_images:
            idir.mkdir(parents=True, exist_ok=True)
            fname = f"{images_dir}/{s.image_id}{Path(s.path).suffix}"
            shutil.copy2(s.path, jpath.parent / fname)
        else:
            import os

            fname = os.path.relpath(Path(s.path).resolve(), jpath.parent.resolve())
        ctx = _agcontext_of(s.meta)
        key = json.dumps(to_jsonable(ctx), sort_keys=True)
        if key not in contexts:
            contexts[key] = len(agcontexts)
            agcontexts.append({"id": len(agcontexts), **to_jsonable(ctx)})
        images.append({"id": i, "file_name": fname, "width": int(s.width), "height": int(s.height),
                       "agcontext_id": contexts[key], "agrinav_image_id": s.image_id,
                       "agrinav_meta": to_jsonable(written_meta({k: v for k, v in s.meta.items() if k != "agcontext"}))})
        for b, lab, hard in zip(s.boxes.astype(float), s.labels, s.difficult):
            w, h = float(b[2] - b[0]), float(b[3] - b[1])
            annotations.append({"id": ann_id, "image_id": i, "category_id": int(lab),
                                "bbox": [float(b[0]), float(b[1]), w, h], "area": w * h,
                                "iscrowd": int(bool(hard)),
                                # COCO gives a crowd region an RLE mask: here the box's
                                "segmentation": _box_rle(b, s.width, s.height) if hard else []})
            ann_id += 1
    out = {"info": {"description": f"AgriNav export of {dataset.name}", "version": "1.0"},
           "licenses": [], "categories": CATEGORIES, "agcontexts": agcontexts,
           "images": images, "annotations": annotations}
    jpath.write_text(json.dumps(out))
    return jpath


def _box_rle(box, width: int, height: int) -> dict:
    """COCO's compressed RLE mask of an xyxy box (what a crowd annotation's ``segmentation`` holds)."""
    from pycocotools import mask as mask_utils

    x1, y1, x2, y2 = (float(v) for v in box)
    rle = mask_utils.frPyObjects(np.array([[x1, y1, x2 - x1, y2 - y1]], np.float64), int(height), int(width))[0]
    return {"size": [int(height), int(width)], "counts": rle["counts"].decode("ascii")}
