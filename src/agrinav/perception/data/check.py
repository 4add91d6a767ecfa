"""Dataset checks before training: near-duplicate images, tiles across sets and conflicting boxes.

``agrinav data check SPEC [SPEC ...] [--out DIR]`` looks for three faults of field datasets that no
reader can see in one file:

- **Near-duplicate images**: consecutive video frames, or one photo exported twice, resized or
  recompressed. Split between train and test they leak: the test set then measures memory, not
  detection. Within one set they make a random split leak; ``agrinav data split --group
  near-duplicates`` keeps each group of them in one part.
- **Tiles of one set cut from an image of another** (``tiles:GRID:SPEC``, or tiles written out and
  read back): a crop is no near-duplicate of its photo, so each tile is compared with the pixels under
  it of the photo it names, and with the other sets' tiles of that photo where they overlap
  (:func:`tile_leaks`).
- **Conflicting boxes**: two boxes on one plant (IoU >= ``conflict_iou``, default 0.9), of one class (a
  double annotation: a detector can match only one of them, so the other counts as a miss) or of the
  two classes (a label conflict: rice and weed on the same plant).

Near-duplicates are found by a perceptual hash (pHash, after C. Zauner, "Implementation and
benchmarking of perceptual image hash functions", 2010): the image in grey (ITU-R 601 luma), shrunk to
32 x 32 px by area averaging, its 2-D DCT (orthonormal, ``cv2.dct``); bit ``8u + v`` is 1 where the
coefficient ``(u, v)`` of the 8 x 8 lowest frequencies exceeds their median: 64 bits. For an image with
texture (no two coefficients tied) 32 of them are 1, so two such hashes differ in an even number of
bits (``--max-distance 7`` acts as 6); the DC bit is nearly always 1. A flat frame hashes to 1 or 0. Two images are near-duplicates when their hashes differ in at most
``max_distance`` bits (Hamming distance; default 8 of 64). The hash ignores size, compression and brightness; it does not see a mirrored copy, and a
strongly cropped one only partly. ``--copies N`` measures both on your own images (DATASETS.md has the
figures for CWFID and the synthetic generator; a difference hash, tried first, separated them less
well). Near-duplicate groups are the connected components of the near-duplicate pairs (a video's
frames chain into one group even when its first and last frames differ).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .sample import CLASS_NAMES, DetectionDataset

#: bits (of 64) by which two perceptual hashes may differ for their images to count as near-duplicates
MAX_DISTANCE = 8
#: IoU at or above which two boxes of one image are taken to lie on one plant
CONFLICT_IOU = 0.9
#: examples of each kind printed (all of them are in check.json)
SHOWN = 10


def phash(image: np.ndarray) -> int:
    """The 64-bit perceptual hash of an H x W x 3 uint8 RGB (or H x W grey) image (module docstring)."""
    import cv2

    a = np.asarray(image)
    grey = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY) if a.ndim == 3 else a
    small = cv2.resize(grey.astype(np.float32), (32, 32), interpolation=cv2.INTER_AREA)
    low = cv2.dct(small)[:8, :8].reshape(-1)
    bits = low > np.median(low)
    return int(sum(1 << k for k, b in enumerate(bits) if b))


def dataset_hashes(dataset: DetectionDataset, progress: bool = False) -> np.ndarray:
    """(N,) uint64: :func:`phash` of each image of ``dataset``, in its order (each image read once here)."""
    from agrinav.progress import bar

    return np.array([phash(dataset.load_image(i)) for i in bar(range(len(dataset)), f"hashing {dataset.name}",
                                                                 progress)], dtype=np.uint64)


#: hash comparisons per block of :func:`near_pairs` / :func:`nearest_distance` (about 144 MB of work arrays)
BLOCK_CELLS = 1 << 24


def bit_count(x: np.ndarray) -> np.ndarray:
    """The number of 1 bits of each uint64 (uint8): ``np.bitwise_count`` (numpy >= 2), else by bytes."""
    x = np.asarray(x, dtype=np.uint64)
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(x)
    return np.unpackbits(x[..., None].view(np.uint8), axis=-1).sum(axis=-1, dtype=np.uint8)


def _rows_per_block(m: int, block: int | None) -> int:
    return block if block is not None else max(1, BLOCK_CELLS // max(1, m))


def compare_hashes(a: np.ndarray, b: np.ndarray | None = None, max_distance: int = MAX_DISTANCE,
                   block: int | None = None) -> tuple[list[tuple[int, int, int]], int | None]:
    """One pass over every pair of hashes: within ``a`` (i < j) when ``b`` is None, else between ``a[i]``
    and ``b[j]``. Returns (the ``(i, j, distance)`` of the pairs at Hamming distance <= ``max_distance``,
    sorted by (i, j); the smallest distance of any pair, None when there is no pair)."""
    a = np.asarray(a, dtype=np.uint64).reshape(-1)
    within = b is None
    b = a if within else np.asarray(b, dtype=np.uint64).reshape(-1)
    out: list[tuple[int, int, int]] = []
    best = None
    block = _rows_per_block(len(b), block)
    for s in range(0, len(a), block):
        d = bit_count(a[s:s + block, None] ^ b[None, :])  # [block, M] uint8
        if within:  # each pair once, and not an image with itself
            d[np.tril_indices(len(d), k=s, m=d.shape[1])] = 65
        ii, jj = np.nonzero(d <= max_distance)
        out.extend((int(i + s), int(j), int(d[i, j])) for i, j in zip(ii, jj))
        if d.size:
            m = int(d.min())
            best = m if best is None else min(best, m)
    return sorted(out), (None if best is None or best > 64 else best)


def near_pairs(a: np.ndarray, b: np.ndarray | None = None, max_distance: int = MAX_DISTANCE,
               block: int | None = None) -> list[tuple[int, int, int]]:
    """``(i, j, distance)`` of every pair of hashes at Hamming distance <= ``max_distance``: within ``a``
    (i < j) when ``b`` is None, else between ``a[i]`` and ``b[j]``. Sorted by (i, j)."""
    return compare_hashes(a, b, max_distance, block)[0]


def nearest_distance(a: np.ndarray, b: np.ndarray | None = None, block: int | None = None) -> int | None:
    """The smallest Hamming distance between two hashes: within ``a`` (distinct indices) when ``b`` is
    None, else between ``a`` and ``b``; None when there is no pair. How far the closest two images are
    from being called near-duplicates."""
    return compare_hashes(a, b, -1, block)[1]


def groups_of(n: int, pairs: Sequence[tuple[int, int, int]]) -> np.ndarray:
    """(n,) int: a group id per item, the smallest index of its connected component under ``pairs``
    (union-find); an item in no pair is its own group."""
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j, _ in pairs:
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return np.array([root(i) for i in range(n)], dtype=np.int64)


def box_conflicts(sample, iou: float = CONFLICT_IOU) -> list[dict]:
    """Pairs of boxes of one sample at IoU >= ``iou``: ``{"boxes": [i, j], "labels", "xyxy", "iou", "kind"}``
    with kind ``same_class`` (a double annotation) or ``class_conflict`` (one plant, both classes).
    ``boxes`` number the boxes the reader kept (a file's dropped boxes, e.g. degenerate ones, are not
    counted: ``xyxy``, as read, finds them in the file)."""
    import torch
    from torchvision.ops import box_iou

    boxes = np.asarray(sample.boxes, np.float64).reshape(-1, 4)
    if len(boxes) < 2:
        return []
    m = box_iou(torch.from_numpy(boxes), torch.from_numpy(boxes)).numpy()
    labels = np.asarray(sample.labels).reshape(-1)
    out = []
    for i, j in zip(*np.nonzero(np.triu(m, 1) >= iou)):
        li, lj = int(labels[i]), int(labels[j])
        out.append({"boxes": [int(i), int(j)], "labels": [CLASS_NAMES.get(li, str(li)), CLASS_NAMES.get(lj, str(lj))],
                    "xyxy": [[round(float(v), 1) for v in boxes[i]], [round(float(v), 1) for v in boxes[j]]],
                    "iou": round(float(m[i, j]), 4), "kind": "same_class" if li == lj else "class_conflict"})
    return out


#: the copies :func:`copy_distances` makes of each image: name -> what it does
COPIES = {
    "half size, JPEG 50": "shrunk to half size (area) and saved as JPEG at quality 50",
    "brightness x1.15": "every pixel value times 1.15, clipped",
    "shift 1 %": "cropped by 1 % of its width at the left (a camera moving between frames)",
    "shift 3 %": "cropped by 3 % of its width at the left",
    "shift 5 %": "cropped by 5 % of its width at the left",
    "mirrored": "flipped left to right (not a near-duplicate for the hash)",
}


def _copy(image: np.ndarray, name: str) -> np.ndarray:
    import io

    import cv2
    from PIL import Image

    h, w = image.shape[:2]
    if name == "half size, JPEG 50":
        small = cv2.resize(image, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
        buf = io.BytesIO()
        Image.fromarray(small).save(buf, "JPEG", quality=50)
        return np.asarray(Image.open(buf).convert("RGB"))
    if name == "brightness x1.15":
        return np.clip(image.astype(np.float64) * 1.15, 0, 255).astype(np.uint8)
    if name.startswith("shift"):
        return image[:, int(w * float(name.split()[1]) / 100):]
    if name == "mirrored":
        return image[:, ::-1]
    raise ValueError(f"copy {name!r}: must be one of {', '.join(COPIES)}")


def copy_distances(dataset: DetectionDataset, limit: int = 100, max_distance: int = MAX_DISTANCE,
                   progress: bool = False) -> dict:
    """How many hash bits each kind of copy of :data:`COPIES` moves an image, over the first ``limit``
    images of ``dataset``: ``{copy: {"median", "max", "caught"}}`` with ``caught`` the share within
    ``max_distance`` bits. Set beside the closest two distinct images of your data (``nearest_bits``
    of :func:`check_datasets`), it shows which ``--max-distance`` separates copies from other frames."""
    from agrinav.progress import bar

    n = min(len(dataset), int(limit))
    bits: dict[str, list[int]] = {k: [] for k in COPIES}
    for i in bar(range(n), f"copies of {dataset.name}", progress):
        image = dataset.load_image(i)
        h = phash(image)
        for k in COPIES:
            bits[k].append(bin(h ^ phash(_copy(image, k))).count("1"))
    return {k: {"median": float(np.median(v)), "max": int(max(v)),
                "caught": float(np.mean(np.asarray(v) <= max_distance))} if v else None for k, v in bits.items()}


#: the smallest side, px, of the pixels two tiles of one photo share that :func:`tile_leaks` compares
MIN_SHARED_PX = 16
#: grey-level spread (standard deviation, 0-255) under which a crop is featureless: blown-out sky, a black
#: border, saturated water hash alike in any photo, so :func:`tile_leaks` does not compare such a crop
MIN_TEXTURE = 4.0


def _crop(image: np.ndarray, region, extent: tuple[float, float]) -> np.ndarray | None:
    """The pixels of ``image`` under ``region`` = (x0, y0, x1, y1), given in a frame of ``extent`` =
    (width, height) units that spans the whole image (the image may be rescaled); None when the crop is
    under ``MIN_SHARED_PX`` a side."""
    sx, sy = image.shape[1] / extent[0], image.shape[0] / extent[1]
    x0, y0 = max(int(round(region[0] * sx)), 0), max(int(round(region[1] * sy)), 0)
    x1, y1 = min(int(round(region[2] * sx)), image.shape[1]), min(int(round(region[3] * sy)), image.shape[0])
    return image[y0:y1, x0:x1] if x1 - x0 >= MIN_SHARED_PX and y1 - y0 >= MIN_SHARED_PX else None


def _textured(crop: np.ndarray | None) -> bool:
    """Whether ``crop`` has the texture a hash can tell apart from another photo's (``MIN_TEXTURE``)."""
    if crop is None:
        return False
    a = np.asarray(crop, np.float32)
    grey = a @ np.array([0.299, 0.587, 0.114], np.float32) if a.ndim == 3 else a
    return float(grey.std()) >= MIN_TEXTURE


def _bits(a: int, b: int) -> int:
    return bin(int(a) ^ int(b)).count("1")


def _same_aspect(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Two (width, height) of one photo at any resolution: equal aspect ratios, within 2 %."""
    return abs(a[0] * b[1] - a[1] * b[0]) <= 0.02 * a[0] * b[1]


def tile_origins(datasets: dict[str, DetectionDataset]) -> dict[str, list]:
    """Per set, :func:`~.tiles.tile_origin` of each of its images (None for an image that is no tile)."""
    from .tiles import tile_origin

    return {name: [tile_origin(s) for s in ds.samples] for name, ds in datasets.items()}


def tile_leaks(datasets: dict[str, DetectionDataset], hashes: dict[str, np.ndarray],
               max_distance: int = MAX_DISTANCE, origins: dict[str, list] | None = None) -> list[dict]:
    """Tiles (``tiles:GRID:SPEC``, or tiles written out and read back) of one set cut from an image of
    another set, which the whole-image hashes cannot see (a tile is a crop, not a copy). Per pair of sets:

    - ``tile_of_image``: a tile of one set whose photo (:func:`~.tiles.tile_origin`: its id, where the
      tile lies in it and its size) is an image of the other set with that id and aspect ratio: the
      image's pixels under the tile are hashed and compared with the tile's hash;
    - ``tiles_of_one_photo``: a tile of each set cut from one photo (same id and aspect ratio, at any
      resolution) where the two overlap: the pixels they share (at least ``MIN_SHARED_PX`` a side in
      each) are hashed in both.

    The id proposes, the pixels decide: a pair is reported when the two hashes differ in at most
    ``max_distance`` bits, so two photos that only share a name (COCO's numeric ids) are not, unless
    the crops compared are featureless (under ``MIN_TEXTURE``: not compared, as any two such crops hash
    alike). Tiles of one photo that share no pixels (a grid ``@0``) are not compared. ``hashes``: each
    set's :func:`dataset_hashes` (a tile's is its own pixels'). Each image is read once per photo it is
    compared for. Returns ``{"kind", "set_a", "a", "set_b", "b", "photo", "distance"}`` per pair, ``a``
    the tile (for ``tile_of_image``) and ``set_a`` before ``set_b`` in ``datasets`` otherwise.
    ``origins``: :func:`tile_origins` where already computed."""
    origins = origins or tile_origins(datasets)
    names = list(datasets)
    found: list[dict] = []

    def pair(kind, set_a, i, set_b, j, photo, d):
        found.append({"kind": kind, "set_a": set_a, "a": _where(datasets[set_a].samples[i]), "set_b": set_b,
                      "b": _where(datasets[set_b].samples[j]), "photo": photo, "distance": d})

    for u, first in enumerate(names):
        for second in names[u + 1:]:
            for tiles_in, images_in in ((first, second), (second, first)):
                whole: dict[str, list[int]] = {}
                for j, s in enumerate(datasets[images_in].samples):
                    if origins[images_in][j] is None:
                        whole.setdefault(str(s.image_id), []).append(j)
                wanted: dict[int, list[int]] = {}  # image j -> the tiles i that name it (each image read once)
                for i, o in enumerate(origins[tiles_in]):
                    for j in whole.get(o[0], []) if o is not None else []:
                        wanted.setdefault(j, []).append(i)
                for j, tiles in wanted.items():
                    b = datasets[images_in].samples[j]
                    image = None
                    for i in tiles:
                        _, cut, photo_size = origins[tiles_in][i]
                        if not _same_aspect((b.width, b.height), photo_size):
                            continue  # another aspect ratio: not that photo
                        image = datasets[images_in].load_image(j) if image is None else image
                        crop = _crop(image, cut, photo_size)
                        if not _textured(crop):
                            continue
                        d = _bits(phash(crop), hashes[tiles_in][i])
                        if d <= max_distance:
                            pair("tile_of_image", tiles_in, i, images_in, j, origins[tiles_in][i][0], d)
            # tiles of one photo on both sides: grouped by the photo's id, each tile read once per photo
            by_photo: dict[str, tuple[list[int], list[int]]] = {}
            for side, name in enumerate((first, second)):
                for k, o in enumerate(origins[name]):
                    if o is not None:
                        by_photo.setdefault(o[0], ([], []))[side].append(k)
            for photo, (a_idx, b_idx) in by_photo.items():
                if not a_idx or not b_idx:
                    continue
                a_cuts = np.array([[v / s for v, s in zip(origins[first][i][1], origins[first][i][2] * 2)]
                                   for i in a_idx])  # in units of the photo's width and height
                b_cuts = np.array([[v / s for v, s in zip(origins[second][j][1], origins[second][j][2] * 2)]
                                   for j in b_idx])
                lo = np.maximum(a_cuts[:, None, :2], b_cuts[None, :, :2])
                hi = np.minimum(a_cuts[:, None, 2:], b_cuts[None, :, 2:])
                overlapping = np.argwhere(np.all(hi > lo, axis=-1))
                images: dict[tuple[str, int], np.ndarray] = {}

                def image_of(name, k):
                    if (name, k) not in images:
                        images[(name, k)] = datasets[name].load_image(k)
                    return images[(name, k)]

                for x, y in overlapping:
                    i, j = a_idx[x], b_idx[y]
                    if not _same_aspect(origins[first][i][2], origins[second][j][2]):
                        continue
                    crops = []
                    for name, k, cut in ((first, i, a_cuts[x]), (second, j, b_cuts[y])):
                        region = (lo[x, y, 0] - cut[0], lo[x, y, 1] - cut[1], hi[x, y, 0] - cut[0], hi[x, y, 1] - cut[1])
                        crops.append(_crop(image_of(name, k), region, (cut[2] - cut[0], cut[3] - cut[1])))
                    if not (_textured(crops[0]) and _textured(crops[1])):
                        continue
                    d = _bits(phash(crops[0]), phash(crops[1]))
                    if d <= max_distance:
                        pair("tiles_of_one_photo", first, i, second, j, photo, d)
    return found


def image_files(dataset: DetectionDataset) -> frozenset | None:
    """What the set's images are on disk: each sample's resolved file and, for a tile, where in it it lies
    (None for a set with a sample that has no file, e.g. synthetic images)."""
    keys = set()
    for s in dataset.samples:
        if s.path is None:
            return None
        meta = s.meta or {}
        tile = meta.get("tile")
        member = meta.get("archive_member")  # ARCHIVE:member; path is a fresh temporary copy
        where = _member_file(str(member)) if member else str(Path(s.path).resolve())
        keys.add((where, json.dumps(tile, sort_keys=True, default=str) if tile else None))
    return frozenset(keys)


def _member_file(member: str) -> str:
    """``ARCHIVE:member`` with the archive's path resolved (the archive is the first prefix that is a file)."""
    i = member.find(":")
    while i > 0:
        if Path(member[:i]).is_file():
            return f"{Path(member[:i]).resolve()}:{member[i + 1:]}"
        i = member.find(":", i + 1)
    return member


def _where(sample) -> str:
    """How a report names an image: its file (or archive member), else its id."""
    return sample.source or str(sample.image_id)


def check_datasets(datasets: dict[str, DetectionDataset], max_distance: int = MAX_DISTANCE,
                   conflict_iou: float = CONFLICT_IOU, progress: bool = False,
                   hashes: dict[str, np.ndarray] | None = None) -> dict:
    """The report of ``agrinav data check`` for ``{name: dataset}`` (JSON-ready): per set its images,
    near-duplicate pairs and groups and box conflicts; ``within`` (each set's near-duplicate pairs),
    ``across`` (pairs between two sets: a leak when they are train and test), ``tiles_across`` (a tile
    of one set cut from an image, or sharing pixels with a tile, of another: :func:`tile_leaks`) and
    ``conflicts``.
    ``hashes``: each set's :func:`dataset_hashes` where already computed (e.g. while decoding)."""
    hashes = dict(hashes or {})
    for name, ds in datasets.items():
        if name not in hashes:
            hashes[name] = dataset_hashes(ds, progress)
    names = list(datasets)
    report: dict = {"parameters": {"max_distance": int(max_distance), "conflict_iou": float(conflict_iou)},
                    "sets": {}, "within": {}, "across": [], "conflicts": []}
    for name in names:
        ds = datasets[name]
        pairs, nearest = compare_hashes(hashes[name], max_distance=max_distance)
        groups = groups_of(len(ds), pairs)
        sizes = np.bincount(groups, minlength=len(ds)) if len(ds) else np.zeros(0, np.int64)
        conflicts = [{"set": name, "image": _where(s), **c} for s in ds.samples for c in box_conflicts(s, conflict_iou)]
        report["conflicts"].extend(conflicts)
        report["within"][name] = [{"a": _where(ds.samples[i]), "b": _where(ds.samples[j]), "distance": d}
                                  for i, j, d in pairs]
        report["sets"][name] = {
            "images": len(ds), "near_duplicate_pairs": len(pairs), "nearest_bits": nearest,
            "near_duplicate_groups": int((sizes >= 2).sum()), "images_in_groups": int(sizes[sizes >= 2].sum()),
            "box_conflicts": {k: sum(1 for c in conflicts if c["kind"] == k) for k in ("same_class", "class_conflict")}}
    report["nearest_bits_across"] = {}
    for x, first in enumerate(names):
        for second in names[x + 1:]:
            pairs, nearest = compare_hashes(hashes[first], hashes[second], max_distance)
            report["nearest_bits_across"][f"{first} | {second}"] = nearest
            for i, j, d in pairs:
                report["across"].append({"set_a": first, "a": _where(datasets[first].samples[i]),
                                         "set_b": second, "b": _where(datasets[second].samples[j]), "distance": d})
    origins = tile_origins(datasets)
    report["tiles_across"] = tile_leaks(datasets, hashes, max_distance, origins) if len(names) > 1 else []
    report["tiles"] = tile_counts(datasets, origins)
    return report


def tile_counts(datasets: dict[str, DetectionDataset], origins: dict[str, list] | None = None) -> dict:
    """Per set holding tiles: ``{"tiles": n, "photo_elsewhere": m}``, its tiles that say where they lie
    in their photo, and how many of those name a photo that another set holds (as an image of that id,
    or as tiles of it): the ones :func:`tile_leaks` can compare. A photo present under another name is
    not found; a report that says so tells "compared and clean" from "never compared". ``origins``:
    :func:`tile_origins` where already computed."""
    origins = origins or tile_origins(datasets)
    ids = {name: {str(s.image_id) for s, o in zip(ds.samples, origins[name]) if o is None}
           | {o[0] for o in origins[name] if o is not None} for name, ds in datasets.items()}
    out = {}
    for name in datasets:
        tiles = [o for o in origins[name] if o is not None]
        if tiles:
            elsewhere = set().union(*(ids[m] for m in datasets if m != name))
            out[name] = {"tiles": len(tiles), "photo_elsewhere": sum(1 for o in tiles if o[0] in elsewhere)}
    return out


def report_text(report: dict, shown: int = SHOWN) -> str:
    """The printed summary of :func:`check_datasets`: a line per set, then the first ``shown`` examples
    of each finding."""
    lines = []
    for name, s in report["sets"].items():
        bc = s["box_conflicts"]
        near = "" if s["nearest_bits"] is None else f" (the closest two {s['nearest_bits']} bits apart)"
        lines.append(f"{name}: {s['images']} images{near}; {s['near_duplicate_pairs']} near-duplicate pairs in "
                     f"{s['near_duplicate_groups']} groups ({s['images_in_groups']} images); box conflicts: "
                     f"{bc['same_class']} double annotations, {bc['class_conflict']} rice-and-weed on one plant")
    across = report["across"]
    if len(report["sets"]) > 1:
        closest = [v for v in report["nearest_bits_across"].values() if v is not None]
        lines.append(f"across sets: {len(across)} near-duplicate pairs"
                     + (f" (the closest two images {min(closest)} bits apart)" if closest else "")
                     + (" - an image of one set is (nearly) an image of another: if they are train and test, the "
                        "test set leaks" if across else ""))
    for p in across[:shown]:
        lines.append(f"  {p['set_a']} {p['a']}  ~  {p['set_b']} {p['b']}  ({p['distance']} bits)")
    tiled = report.get("tiles_across", [])
    if len(report["sets"]) > 1:
        for name, c in report.get("tiles", {}).items():
            lines.append(f"{name}: {c['tiles']} tiles, {c['photo_elsewhere']} of them naming a photo another set "
                         f"holds (compared by pixels; a photo under another name is not found)")
    if tiled:
        of_image = sum(1 for p in tiled if p["kind"] == "tile_of_image")
        lines.append(f"across sets: {of_image} pairs of a tile and the image of another set it was cut from, "
                     f"{len(tiled) - of_image} pairs of tiles of one photo sharing pixels - if they are train and "
                     f"test, the test set leaks")
    for p in tiled[:shown]:
        what = "is cut from" if p["kind"] == "tile_of_image" else f"shares pixels of {p['photo']} with"
        lines.append(f"  {p['set_a']} {p['a']}  {what}  {p['set_b']} {p['b']}  ({p['distance']} bits)")
    for name, pairs in report["within"].items():
        for p in pairs[:shown]:
            lines.append(f"  within {name}: {p['a']}  ~  {p['b']}  ({p['distance']} bits)")
    for c in report["conflicts"][:shown]:
        what = "double annotation" if c["kind"] == "same_class" else "rice and weed on one plant"
        lines.append(f"  {c['set']} {c['image']}: {c['labels'][0]} {c['xyxy'][0]} and {c['labels'][1]} "
                     f"{c['xyxy'][1]} at IoU {c['iou']:.2f}: {what}")
    more = (len(across) > shown or len(tiled) > shown or any(len(v) > shown for v in report["within"].values())
            or len(report["conflicts"]) > shown)
    if more:
        lines.append(f"  (the first {shown} of each; all of them in check.json with --out)")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``agrinav data check SPEC [SPEC ...]``: near-duplicate images within and across the sets, and
    conflicting boxes; with ``--out DIR`` also ``DIR/check.json``. Exit 1 with ``--strict`` when a
    near-duplicate or a tile spans two sets or a box conflict is found."""
    from agrinav.config import int_at_least

    from . import open_dataset, parse_class_map
    from .voc import ReadParams

    prog = prog or "python -m agrinav.perception.data check"
    import textwrap

    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            "Check detection datasets before training: near-duplicate images within each set and across the sets "
            "(a train image that is nearly a test image makes the test measure memory), tiles of one set cut from "
            "an image of another, and two boxes on one plant "
            "(a double annotation, or rice and weed on the same plant).", 100),
        epilog="Near-duplicates: a 64-bit perceptual hash (pHash: the lowest 8 x 8 DCT frequencies of the image "
               "at 32 x 32 px, each above or below their median) per image; pairs differing in at most "
               "--max-distance bits. It sees resized, recompressed and brightened copies and frames shifted "
               "by a few per cent, not mirrored ones; --copies measures that on your images. A tile "
               "(tiles:GRID:SPEC, or tiles written by data split) is also compared with the pixels under it of "
               "the photo it names in the other sets, and with their tiles of that photo. "
               "docs/DATASETS.md (\"Checking a dataset\").\n"
               f"Example: {prog} voc:/data/rice_split/train voc:/data/rice_split/test --out runs/check\n"
               f"Keep near-duplicates in one part when splitting: agrinav data split voc:/data/rice --group "
               "near-duplicates --out /data/rice_split")
    ap.add_argument("specs", nargs="+", metavar="SPEC",
                    help="dataset specs: voc:PATH, coco:PATH, cwfid:PATH[:train|test], synthetic:SEED:COUNT, tiles:GRID:SPEC")
    ap.add_argument("--out", default=None, help="also write check.json into this folder")
    ap.add_argument("--max-distance", type=int_at_least(0, "--max-distance", hi=64), default=MAX_DISTANCE,
                    metavar="BITS", help=f"hash bits two near-duplicates may differ in, 0-64 (default {MAX_DISTANCE})")
    ap.add_argument("--conflict-iou", type=float, default=CONFLICT_IOU, metavar="IOU",
                    help=f"IoU from which two boxes count as one plant, in (0, 1] (default {CONFLICT_IOU})")
    ap.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                    help="map an unknown class name to rice, weed or ignore (repeatable)")
    ap.add_argument("--skip-bad", action="store_true", help="skip bad files (counted) instead of stopping")
    ap.add_argument("--keep-empty", action="store_true",
                    help="also check the images without a valid box (left out by default, as training leaves them "
                         "out; data split --keep-empty keeps them)")
    ap.add_argument("--strict", action="store_true",
                    help="exit 1 when a near-duplicate or a tile spans two sets or a box conflict is found")
    ap.add_argument("--copies", type=int_at_least(0, "--copies"), default=0, metavar="N",
                    help="also measure, on the first N images of each set, how many bits a resized and "
                         "recompressed, a brighter, a shifted and a mirrored copy of an image are from it: what "
                         "--max-distance separates on your data (default 0: not measured)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    if not 0.0 < a.conflict_iou <= 1.0:
        ap.error(f"--conflict-iou {a.conflict_iou}: must be in (0, 1]")
    if a.out and Path(a.out).exists() and not Path(a.out).is_dir():
        ap.error(f"--out {a.out}: exists and is not a folder")
    cmap = parse_class_map(a.class_map, "--class-map") or None
    datasets: dict[str, DetectionDataset] = {}
    hashes: dict[str, np.ndarray] = {}
    files: dict[str, frozenset | None] = {}
    for spec in a.specs:
        if spec in datasets:
            ap.error(f"{spec} is given twice")
        ds = open_dataset(spec, skip_bad=a.skip_bad, class_map=cmap,
                          params=ReadParams(keep_empty=True) if a.keep_empty else None)
        files[spec] = image_files(ds)
        same = next((other for other, f in files.items() if other != spec and f and f == files[spec]), None)
        if same:  # voc:A and voc:A/ would be checked against each other, every image a "leak"
            ap.error(f"{same} and {spec} hold the same {len(files[spec])} image files: each image would be its own "
                     f"leak; give each set once")
        hashed: dict[int, int] = {}  # each image hashed in the decoding pass, not decoded a second time
        datasets[spec] = ds.decoded(skip_bad=a.skip_bad, progress=not a.quiet,
                                    each=lambda sample, image: hashed.__setitem__(id(sample), phash(image)))
        hashes[spec] = np.array([hashed[id(x)] for x in datasets[spec].samples], dtype=np.uint64)
    report = check_datasets(datasets, a.max_distance, a.conflict_iou, progress=not a.quiet, hashes=hashes)
    report["dropped"] = {name: ds.report.to_dict() if ds.report else {} for name, ds in datasets.items()}
    for name, ds in datasets.items():  # what the readers left out is not checked: say so
        if ds.report and ds.report.counts:
            print(f"{name}: not checked, as the reader dropped them: {ds.report.summary()}"
                  + ("" if a.keep_empty else " (--keep-empty checks the images without a box too)"
                     if ds.report.counts.get("no_valid_box") else ""))
    print(report_text(report))
    if a.copies:
        report["copies"] = {name: copy_distances(ds, a.copies, a.max_distance, not a.quiet) for name, ds in datasets.items()}
        for name, table in report["copies"].items():
            print(f"copies of the first {min(a.copies, len(datasets[name]))} images of {name} (hash bits from the "
                  f"original: median, max; share within --max-distance {a.max_distance}):")
            for k, v in table.items():
                if v:
                    print(f"  {k:<20} {v['median']:5.1f} {v['max']:3d}  {100 * v['caught']:5.1f} %")
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "check.json").write_text(json.dumps(report, indent=1))
        print(f"wrote {out / 'check.json'}")
    found = bool(report["across"] or report["tiles_across"] or report["conflicts"])
    return 1 if a.strict and found else 0
