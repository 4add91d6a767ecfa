"""Stage 3 of the spec's pipeline: paired (image, boxes) tensors, resized, augmented, normalised.

``TorchDetectionDataset(dataset, size, train)[i]`` -> (image FloatTensor [3, H, W] ImageNet-normalised,
target {"boxes": FloatTensor [K, 4] xyxy in resized pixels, "labels": LongTensor [K], "difficult":
BoolTensor [K], "image_id": str, "orig_size": (h, w)}). Boxes scale with the image: x' = x * W_out / W_in, y' = y * H_out / H_in.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset, WeightedRandomSampler
from torchvision import tv_tensors

from .augment import AugmentParams, build_transforms
from .sample import WEED, DetectionDataset


class TorchDetectionDataset(Dataset):
    """A torch Dataset over a :class:`DetectionDataset` (see module docstring).

    ``size``: int (square) or (h, w): 192 (lightweight, CPU), 512 (lightweight, GPU),
    (600, 1000) (WeedDet). ``train=True`` drops boxes that left the image after augmentation;
    ``augment`` defaults to ``train``.
    """

    def __init__(self, dataset: DetectionDataset, size=192, train: bool = False, augment: bool | None = None,
                 params: AugmentParams | None = None):
        self.dataset = dataset
        self.size = size
        self.train = train
        self.augment = train if augment is None else augment
        self.transforms = build_transforms(size, train=train, augment=self.augment, params=params)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        s = self.dataset.samples[i]
        arr = self.dataset.load_image(i)
        h, w = arr.shape[:2]
        if s.image is not None or not arr.flags.writeable:  # never let a transform touch a shared image
            arr = arr.copy()
        img = tv_tensors.Image(torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1).contiguous())
        target = {
            "boxes": tv_tensors.BoundingBoxes(torch.from_numpy(s.boxes.copy()), format="XYXY", canvas_size=(h, w)),
            "labels": torch.from_numpy(s.labels.copy()),
            "difficult": torch.from_numpy(s.difficult.copy()),
        }
        img, target = self.transforms(img, target)
        return img.as_subclass(torch.Tensor), {
            "boxes": target["boxes"].as_subclass(torch.Tensor).to(torch.float32).reshape(-1, 4),
            "labels": target["labels"].to(torch.int64).reshape(-1),
            "difficult": target["difficult"].to(torch.bool).reshape(-1),
            "image_id": s.image_id,
            "orig_size": (int(h), int(w)),
        }


def collate(batch):
    """list of (image, target) -> (Tensor [B, 3, H, W], list of targets)."""
    images, targets = zip(*batch)
    return torch.stack(list(images)), list(targets)


def sample_weights(dataset, weed_factor: float = 5.0) -> np.ndarray:
    """Per-image sampling weight: ``weed_factor`` for an image containing a weed box, else 1."""
    ds = getattr(dataset, "dataset", dataset)
    return np.array([weed_factor if np.any(s.labels == WEED) else 1.0 for s in ds.samples], dtype=np.float64)


def oversample_sampler(dataset, weed_factor: float = 5.0, seed: int = 0,
                       num_samples: int | None = None) -> WeightedRandomSampler:
    """WeightedRandomSampler drawing weed-containing images ``weed_factor`` times as often (spec: 5x).

    ``dataset`` is a DetectionDataset or a TorchDetectionDataset; ``num_samples`` defaults to its
    length (one epoch = as many draws as images), with replacement, seeded.
    """
    if weed_factor <= 0:
        raise ValueError("weed_factor must be > 0")
    w = sample_weights(dataset, weed_factor)
    if len(w) == 0:
        raise ValueError("cannot oversample an empty dataset")
    g = torch.Generator().manual_seed(int(seed))
    return WeightedRandomSampler(torch.as_tensor(w, dtype=torch.double), num_samples=num_samples or len(w),
                                 replacement=True, generator=g)
