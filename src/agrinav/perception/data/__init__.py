"""Detection data: readers (VOC, COCO, CWFID), synthetic paddy images, splits, augmentation, torch glue.

Contract (see also docs/DATASETS.md): labels 1 = rice (protected crop), 2 = weed; boxes
[x1, y1, x2, y2] float pixels, origin top-left; images H x W x 3 uint8 RGB.

``open_dataset(spec)`` spec strings:
  ``voc:PATH``                      consolidated images/ + annotations/, a mixed folder, or a zip/tar
  ``coco:PATH``                     a COCO json, or a folder with annotations.json + images
  ``cwfid:PATH[:train|test]``       CWFID (image 28 in test only: 39 train / 21 test); ``cwfid:`` or
                                    ``cwfid::test``: the copy in ``$AGRINAV_DATA_DIR/cwfid``
  ``synthetic:SEED:COUNT[:SIZE[:VIEW]]``  synthetic paddy images (VIEW top|oblique|mixed)
  ``tiles:GRID:SPEC``               the overlapping tiles of SPEC's images (GRID ``2x2``, ``3x2@0.25``,
                                    ``640px``; :mod:`.tiles`)

Environment variables in PATH (``$AGRINAV_DATA_DIR/...``, quoted so the shell leaves it) are expanded.
"""

from __future__ import annotations

import os
from pathlib import Path

from .sample import (CLASS_NAMES, IMAGENET_MEAN, IMAGENET_STD, LIGHTWEIGHT_CPU_SIZE, LIGHTWEIGHT_GPU_SIZE, RICE,
                     WEED, WEEDDET_SIZE, DatasetError, DetectionDataset, DropReport, Sample, default_label,
                     map_class, merge, parse_class_map)
from .voc import ConsolidateReport, ReadParams, consolidate, parse_voc_xml, read_voc, write_voc
from .coco import read_coco, write_coco
from .cwfid import CWFID_CITATION, cwfid_split, read_cwfid
from .splits import split_dataset, split_indices
from .stats import dataset_stats, save_stats, stats_table

__all__ = [
    "CLASS_NAMES", "IMAGENET_MEAN", "IMAGENET_STD", "WEEDDET_SIZE", "LIGHTWEIGHT_CPU_SIZE", "LIGHTWEIGHT_GPU_SIZE",
    "RICE", "WEED", "DatasetError", "DetectionDataset", "DropReport", "Sample", "default_label", "map_class", "parse_class_map",
    "merge", "ConsolidateReport", "ReadParams", "consolidate", "parse_voc_xml", "read_voc", "write_voc",
    "read_coco", "write_coco", "CWFID_CITATION", "cwfid_split", "read_cwfid", "split_dataset", "split_indices",
    "dataset_stats", "save_stats", "stats_table", "open_dataset", "TorchDetectionDataset", "collate",
    "oversample_sampler", "AugmentParams", "build_transforms", "SyntheticPaddyParams", "generate",
]


def open_dataset(spec: str, skip_bad: bool = False, class_map: dict | None = None,
                 params: ReadParams | None = None, progress: bool = False) -> DetectionDataset:
    """Open a dataset from a spec string (see the module docstring). Errors are DatasetError.
    ``progress``: a bar on stderr while a synthetic set renders."""
    if not isinstance(spec, str) or ":" not in spec:
        raise DatasetError(None, f"dataset spec {spec!r} must look like voc:PATH, coco:PATH, "
                                 f"cwfid:PATH[:train|test], synthetic:SEED:COUNT[:SIZE] or tiles:GRID:SPEC")
    kind, rest = spec.split(":", 1)
    kind = kind.strip().lower()
    if kind == "tiles":
        from .tiles import split_tiles_spec, tile_dataset

        grid, inner = split_tiles_spec(spec)
        return tile_dataset(open_dataset(inner, skip_bad=skip_bad, class_map=class_map, params=params,
                                         progress=progress), grid, name=spec,
                            keep_empty=(params or ReadParams()).keep_empty)
    if kind in ("voc", "coco"):
        rest = os.path.expandvars(rest)  # a quoted '$AGRINAV_DATA_DIR/...' works as in train configs
    if kind == "voc":
        return read_voc(rest, class_map=class_map, skip_bad=skip_bad, params=params, name=spec)
    if kind == "coco":
        return read_coco(rest, class_map=class_map, skip_bad=skip_bad, params=params, name=spec)
    if kind == "cwfid":
        split = None
        path = rest
        head, sep, tail = rest.rpartition(":")
        if sep and tail in ("train", "test", "all"):
            path, split = head, (None if tail == "all" else tail)
        elif sep and tail and "/" not in tail and "\\" not in tail and Path(os.path.expandvars(head)).is_dir():
            raise DatasetError(None, f"{spec}: unknown CWFID split {tail!r} (train, test or all)")
        if not path.strip():  # cwfid: / cwfid::test -> the copy under $AGRINAV_DATA_DIR
            if not os.environ.get("AGRINAV_DATA_DIR"):
                raise DatasetError(None, f"{spec}: no CWFID path given and AGRINAV_DATA_DIR is not set "
                                         f"(give cwfid:PATH[:train|test])")
            path = str(Path(os.environ["AGRINAV_DATA_DIR"]) / "cwfid")
        ds = read_cwfid(os.path.expandvars(path), split=split, skip_bad=skip_bad, params=params)
        ds.name = spec
        return ds
    if kind == "synthetic":
        from .synthetic import generate

        parts = rest.split(":")
        try:
            seed, count = int(parts[0]), int(parts[1])
            size = int(parts[2]) if len(parts) > 2 and parts[2] else 256
        except (ValueError, IndexError):
            raise DatasetError(None, f"synthetic spec {spec!r} must be synthetic:SEED:COUNT[:SIZE[:VIEW]]") from None
        if len(parts) > 4:
            raise DatasetError(None, f"synthetic spec {spec!r} has {len(parts) - 4} field(s) too many "
                                     f"(synthetic:SEED:COUNT[:SIZE[:VIEW]])")
        view = parts[3] if len(parts) > 3 else "mixed"
        if view not in ("top", "oblique", "mixed"):
            raise DatasetError(None, f"synthetic view {view!r} must be top, oblique or mixed")
        if seed < 0:
            raise DatasetError(None, f"{spec}: SEED must be a non-negative integer")
        if count < 1 or size < 32:
            raise DatasetError(None, f"{spec}: empty dataset (COUNT must be >= 1 and SIZE >= 32)")
        ds = generate(seed, count, size=size, view=view, progress=progress)
        ds.name = spec
        return ds
    raise DatasetError(None, f"unknown dataset kind {kind!r} in {spec!r} (voc, coco, cwfid, synthetic, tiles)")


def __getattr__(name):  # torch-dependent parts load lazily (importing torch costs ~1 s)
    if name in ("TorchDetectionDataset", "collate", "oversample_sampler", "sample_weights"):
        from . import torch_dataset

        return getattr(torch_dataset, name)
    if name in ("AugmentParams", "build_transforms", "CLAHE", "Shift", "RandomShift"):
        from . import augment

        return getattr(augment, name)
    if name in ("SyntheticPaddyParams", "generate", "save_mosaic", "render_image"):
        from . import synthetic

        return getattr(synthetic, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
