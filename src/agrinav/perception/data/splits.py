"""Seeded train/val/test splits stratified by class presence.

Each image falls in one stratum by which classes it contains: (rice only), (weed only),
(rice and weed), (neither). Within a stratum of n images, split k gets ``floor(f_k * n)`` images and
the remaining ``n - sum floor`` go to the splits with the largest fractional remainders
(largest-remainder / Hamilton apportionment, ties to the earlier split), so every stratum - and so
the weed:rice image mix - is divided in the requested proportions up to one image per stratum.

With ``groups`` (one group id per image: ``--group near-duplicates`` gives near-duplicate frames one id,
``--group folder`` the images of one folder) a group's images go to one split together. A group falls
in the stratum of all its images together. The groups are placed largest first (equal sizes in the
seed's order). A group may go to each split whose shortfall of its share of all images is at least
half the group's size (placing it there brings the split closer to its share); of those it goes to the
split its stratum is furthest below its share in (then the larger overall shortfall, then the earlier
split); where none is, to the split with the largest overall shortfall. A greedy rule: the parts keep
their fractions within about one group (a group larger than a part's share goes to a larger part),
but not always as closely as the best assignment would (groups 3, 3, 2, 2, 2 split 0.5 / 0.5 give 7 / 5
where 6 / 6 exists).

The tiles of one image (``tiles:`` specs) always share a split, with or without ``groups``
(:func:`with_tile_groups`).
"""

from __future__ import annotations

import math

import numpy as np

from .sample import DatasetError, DetectionDataset


def stratum(sample) -> tuple[bool, bool]:
    return (sample.has_rice, sample.has_weed)


def _apportion(n: int, fractions: np.ndarray) -> list[int]:
    quotas = fractions * n
    counts = [math.floor(q + 1e-9) for q in quotas]
    rest = n - sum(counts)
    order = sorted(range(len(fractions)), key=lambda k: (-(quotas[k] - counts[k]), k))
    for k in order[:rest]:
        counts[k] += 1
    return counts


def split_indices(dataset: DetectionDataset, fractions=(0.8, 0.1, 0.1), seed: int = 0,
                  groups=None) -> list[list[int]]:
    """Index lists, one per fraction (see module docstring); ``groups``: None, or a group id per image
    whose images must share a split."""
    f = np.asarray(fractions, dtype=np.float64)
    if f.ndim != 1 or len(f) < 1 or np.any(f < 0) or abs(f.sum() - 1.0) > 1e-6:
        raise DatasetError(dataset.name, f"split fractions must be >= 0 and sum to 1, got {tuple(fractions)}")
    rng = np.random.default_rng(seed)
    groups = with_tile_groups(dataset, groups)
    if groups is not None:
        return _split_groups(dataset, f, rng, list(groups))
    strata: dict[tuple[bool, bool], list[int]] = {}
    for i, s in enumerate(dataset.samples):
        strata.setdefault(stratum(s), []).append(i)
    out: list[list[int]] = [[] for _ in f]
    for key in sorted(strata):
        idx = np.asarray(strata[key])
        idx = idx[rng.permutation(len(idx))]
        start = 0
        for k, c in enumerate(_apportion(len(idx), f)):
            out[k].extend(int(v) for v in idx[start:start + c])
            start += c
    return [sorted(o) for o in out]


def with_tile_groups(dataset: DetectionDataset, groups=None) -> list | None:
    """``groups`` (None or a group id per image) joined so that the tiles of one image (``tiles:`` specs,
    :mod:`.tiles`) share a group: its tiles overlap, so one in training and its neighbour in validation
    would show the validation the training's pixels. Unchanged (``groups``) when no image is a tile."""
    from .tiles import tile_source

    sources = [tile_source(s) for s in dataset.samples]
    if all(v is None for v in sources):
        return groups
    if groups is not None and len(groups) != len(dataset):
        raise DatasetError(dataset.name, f"{len(groups)} group ids for {len(dataset)} images")
    parent = list(range(len(dataset)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    first: dict = {}
    for i, key in enumerate(sources):
        for k in ([("tile", key)] if key is not None else []) + ([("group", groups[i])] if groups is not None else []):
            j = first.setdefault(k, i)
            parent[root(i)] = root(j)
    return [root(i) for i in range(len(dataset))]


def _split_groups(dataset: DetectionDataset, f: np.ndarray, rng, groups: list) -> list[list[int]]:
    if len(groups) != len(dataset):
        raise DatasetError(dataset.name, f"{len(groups)} group ids for {len(dataset)} images")
    members: dict = {}
    for i, g in enumerate(groups):
        members.setdefault(g, []).append(i)
    units = sorted(members.values())  # by first index: the order below depends on the seed alone
    strata = [(any(dataset.samples[i].has_rice for i in u), any(dataset.samples[i].has_weed for i in u)) for u in units]
    keys = sorted(set(strata))
    size = {k: sum(len(u) for u, s in zip(units, strata) if s == k) for k in keys}
    total_quota, total = f * len(dataset), np.zeros(len(f))
    quota = {k: f * size[k] for k in keys}
    count = {k: np.zeros(len(f)) for k in keys}
    out: list[list[int]] = [[] for _ in f]
    shuffle = rng.permutation(len(units))
    for u in sorted(range(len(units)), key=lambda u: (-len(units[u]), shuffle[u])):  # the largest groups first
        k, n = strata[u], len(units[u])
        short = np.where(f > 0, total_quota - total, -np.inf)  # each part's shortfall of all images
        fits = short >= n / 2  # placing the group there brings that part closer to its share
        if fits.any():  # among those, the part its stratum is shortest of (then the larger shortfall)
            part = max(np.flatnonzero(fits), key=lambda j: (quota[k][j] - count[k][j], short[j], -j))
        else:
            part = int(np.argmax(short))
        total[part] += len(units[u])
        count[k][part] += len(units[u])
        out[part].extend(units[u])
    return [sorted(o) for o in out]


def image_groups(dataset: DetectionDataset, how: str, max_distance: int | None = None,
                 progress: bool = False, hashes=None) -> list | None:
    """A group id per image for :func:`split_indices`: ``how`` "none" (None: every image alone),
    "near-duplicates" (the connected components of near-duplicate pairs, :mod:`.check`; ``hashes``:
    the images' perceptual hashes where already computed) or "folder" (the folder of each image's file
    or archive member; an in-memory image is its own group)."""
    from pathlib import PurePosixPath

    if how == "none":
        return None
    if how == "near-duplicates":
        from .check import MAX_DISTANCE, dataset_hashes, groups_of, near_pairs

        d = MAX_DISTANCE if max_distance is None else max_distance
        h = dataset_hashes(dataset, progress) if hashes is None else hashes
        return [int(v) for v in groups_of(len(dataset), near_pairs(h, max_distance=d))]
    if how == "folder":
        return [str(PurePosixPath(s.source.replace("\\", "/")).parent) if s.source else f"#{i}"
                for i, s in enumerate(dataset.samples)]
    raise ValueError(f"group {how!r}: must be none, near-duplicates or folder")


def parse_fractions(text: str) -> tuple[float, ...]:
    """``"0.8,0.1,0.1"`` -> (0.8, 0.1, 0.1): 2 (train, val) or 3 (train, val, test) finite fractions
    >= 0 that sum to 1; ValueError saying what is wrong otherwise."""
    try:
        fractions = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        raise ValueError("give comma-separated numbers, e.g. 0.8,0.1,0.1") from None
    if not all(math.isfinite(f) for f in fractions):
        raise ValueError("give finite numbers")
    if not 2 <= len(fractions) <= 3:
        raise ValueError("give 2 (train,val) or 3 (train,val,test) fractions")
    if min(fractions) < 0 or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError("the fractions must be >= 0 and sum to 1")
    return fractions


def split_dataset(dataset: DetectionDataset, fractions=(0.8, 0.1, 0.1), seed: int = 0,
                  names=("train", "val", "test"), groups=None) -> tuple[DetectionDataset, ...]:
    """Seeded stratified split -> one :class:`DetectionDataset` per fraction (default train/val/test);
    ``groups`` as in :func:`split_indices`."""
    parts = split_indices(dataset, fractions, seed, groups)
    labels = list(names) + [f"part{k}" for k in range(len(names), len(parts))]
    # "NAME [train]": not "NAME:train", which for cwfid: reads as the upstream split spec
    return tuple(dataset.subset(p, name=f"{dataset.name} [{labels[k]}]") for k, p in enumerate(parts))


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python -m agrinav.perception.data split SPEC --out DST``: write the seeded stratified split to disk.

    DST gets one folder per split (``train/``, ``val/``, ``test/``; each a consolidated VOC folder, or
    ``annotations.json`` + images with ``--format coco``), ``split.json`` (which image went where, the
    fractions, the seed, the source spec, the ``group`` mode and ``groups_kept_together``) and the spec's
    statistics table (``stats.md``, ``stats.json``).
    Train with ``data.train=["voc:DST/train"]``, ``data.val=["voc:DST/val"]``; evaluate on ``voc:DST/test``.
    """
    import argparse
    import json
    import re
    import shutil
    from collections import Counter
    from pathlib import Path

    from agrinav.config import int_at_least

    from . import open_dataset, parse_class_map
    from .check import MAX_DISTANCE, phash
    from .coco import write_coco
    from .tiles import tile_source
    from .stats import save_stats
    from .voc import ReadParams, write_voc

    prog = prog or "python -m agrinav.perception.data split"
    ap = argparse.ArgumentParser(
        prog=prog,
        description="Split a dataset into train / val / test, seeded and stratified by class presence (rice "
                    "only, weed only, both, neither), and write each part to its own folder.",
        epilog=f"Example: {prog} voc:/data/rice --out /data/rice_split; then "
               "agrinav train ... --set 'data.train=[\"voc:/data/rice_split/train\"]' "
               "--set 'data.val=[\"voc:/data/rice_split/val\"]'")
    ap.add_argument("spec", help="dataset spec: voc:PATH, coco:PATH, cwfid:PATH[:train|test], synthetic:SEED:COUNT, "
                                 "tiles:GRID:SPEC (each photo's tiles kept in one part)")
    ap.add_argument("--out", required=True, help="destination folder (its train/ val/ test/ must not exist yet)")
    ap.add_argument("--fractions", default="0.8,0.1,0.1", help="train,val,test fractions, summing to 1 "
                                                               "(default 0.8,0.1,0.1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the shuffle within each stratum (with --group: of the "
                                                        "order of equal-sized groups) (default 0)")
    ap.add_argument("--format", choices=("voc", "coco"), default="voc", help="layout of each part (default voc)")
    ap.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                    help="map an unknown class name to rice, weed or ignore (repeatable)")
    ap.add_argument("--keep-empty", action="store_true",
                    help="keep images without a valid box (by default they are excluded, as the spec's stage 2 "
                         "does for training)")
    ap.add_argument("--skip-bad", action="store_true", help="skip bad files (counted and listed) instead of stopping")
    ap.add_argument("--group", choices=("none", "near-duplicates", "folder"), default="none",
                    help="keep images together in one part: 'near-duplicates' (frames whose perceptual hashes "
                         "differ in at most --max-distance bits, and chains of them: a video's frames; agrinav data "
                         "check finds them), 'folder' (the images of one folder: one field, one day), or 'none' "
                         "(default: every image on its own)")
    ap.add_argument("--max-distance", type=int_at_least(0, "--max-distance", hi=64), default=None, metavar="BITS",
                    help=f"for --group near-duplicates: hash bits two near-duplicates may differ in (default "
                         f"{MAX_DISTANCE})")
    a = ap.parse_args(argv)
    if a.max_distance is not None and a.group != "near-duplicates":
        ap.error("--max-distance applies to --group near-duplicates only")
    try:
        fractions = parse_fractions(a.fractions)
    except ValueError as e:
        ap.error(f"--fractions {a.fractions!r}: {e}")
    names = ("train", "val", "test")[:len(fractions)]
    dst = Path(a.out)
    if dst.exists() and not dst.is_dir():
        ap.error(f"--out {dst}: exists and is not a folder")
    taken = [str(dst / n) for n in names if (dst / n).exists()]
    if taken:
        ap.error(f"{taken[0]} already exists: choose another --out or remove it")
    ds = open_dataset(a.spec, skip_bad=a.skip_bad, class_map=parse_class_map(a.class_map, "--class-map") or None,
                      params=ReadParams(keep_empty=True) if a.keep_empty else None)
    # every image decoded before any is written: a truncated file is named now (or left out with
    # --skip-bad), not copied into a part to fail in training
    hashed: dict[int, int] = {}  # with --group near-duplicates each image is hashed in this pass
    ds = ds.decoded(skip_bad=a.skip_bad, progress=True,
                    each=(lambda sample, image: hashed.__setitem__(id(sample), phash(image)))
                    if a.group == "near-duplicates" else None)
    if len(ds) == 0:
        raise DatasetError(a.spec, "holds no usable image")
    # every image is written under its id: ids must be unique and usable as file names
    seen: dict[str, object] = {}
    for s in ds.samples:
        safe = re.sub(r"[/\\:]", "_", str(s.image_id))
        if safe in seen:
            raise DatasetError(a.spec, f"two images share the id {safe!r} ({getattr(seen[safe], 'path', None) or '?'} "
                                       f"and {getattr(s, 'path', None) or '?'}): rename one")
        seen[safe] = s
        s.image_id = safe
    groups = image_groups(ds, a.group, a.max_distance, progress=True,
                          hashes=np.array([hashed[id(x)] for x in ds.samples], np.uint64) if hashed else None)
    tiled = any(tile_source(x) is not None for x in ds.samples)
    groups = with_tile_groups(ds, groups)  # one photo's tiles in one part, as split_indices keeps them
    grouping = (f"--group {a.group}" if not tiled else "the tiles of each photo" if a.group == "none"
                else f"--group {a.group} with the tiles of each photo")
    if groups is not None and len(set(groups)) < len(names):
        raise DatasetError(a.spec, f"{grouping} puts its {len(ds)} images in {len(set(groups))} group(s), "
                                   f"fewer than the {len(names)} parts"
                           + (" (every image is in one folder, as in a consolidated folder: group by "
                              "near-duplicates)" if a.group == "folder" and len(set(groups)) == 1 else ""))
    parts = split_dataset(ds, fractions, seed=a.seed, names=names, groups=groups)
    together = 0 if groups is None else sum(1 for n in Counter(groups).values() if n > 1)
    empty = [n for n, p in zip(names, parts) if len(p) == 0]
    if empty and groups is not None:
        sizes = sorted(Counter(groups).values(), reverse=True)
        raise DatasetError(a.spec, f"the {empty[0]} part would be empty: {grouping} gives {len(sizes)} groups "
                                   f"(the largest {', '.join(map(str, sizes[:3]))} images), too coarse for --fractions "
                                   f"{a.fractions}: use a larger fraction for it, or a finer grouping (a smaller "
                                   f"--max-distance, or none)")
    if empty:
        raise DatasetError(a.spec, f"the {empty[0]} part would be empty ({len(ds)} images, split per class-presence "
                                   f"group by --fractions {a.fractions}): use larger fractions for it")
    tmp = dst / ".split_partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    assignment: dict[str, str] = {}
    for name, part in zip(names, parts):
        if a.format == "voc":
            write_voc(part, tmp / name)
        else:
            write_coco(part, tmp / name / "annotations.json")
        for s in part.samples:
            assignment[str(s.image_id)] = name
    for name in names:  # only complete parts appear under DST
        (tmp / name).rename(dst / name)
    tmp.rmdir()
    (dst / "split.json").write_text(json.dumps({
        "source": a.spec, "fractions": dict(zip(names, fractions)), "seed": a.seed, "format": a.format,
        "group": a.group, "tiles_kept_together": tiled, "groups_kept_together": together,
        "counts": {n: len(p) for n, p in zip(names, parts)}, "dropped": ds.report.to_dict() if ds.report else {},
        "images": assignment}, indent=1))
    table = save_stats({f"{a.spec} [{n}]": p for n, p in zip(names, parts)}, dst)
    print(table)
    if groups is not None:
        print(f"{grouping}: {together} groups of several images, each kept in one part")
    print(f"wrote {', '.join(f'{n}/ ({len(p)} images)' for n, p in zip(names, parts))} and split.json to {dst}")
    return 0
