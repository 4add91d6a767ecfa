"""Training augmentations and eval preprocessing, built on torchvision.transforms.v2.

v2 transforms move ``tv_tensors.BoundingBoxes`` together with the image, so a flip, shift or resize
changes boxes exactly as it changes pixels. Spec recipes combined (WeedDet: horizontal flip, random
shift, random brightness, Gaussian blur, CLAHE; lightweight model: horizontal + vertical flips p=0.5,
colour jitter brightness/contrast/saturation 0.3, hue 0.05, ImageNet normalisation):

train: Resize -> RandomHorizontalFlip -> RandomVerticalFlip -> RandomShift -> ColorJitter ->
       GaussianBlur (p) -> CLAHE (p) -> ToDtype(float, scale) -> Normalize(ImageNet) ->
       SanitizeBoundingBoxes (drops boxes that left the image or became < 1 px).
eval:  Resize -> ToDtype -> Normalize -> ClampBoundingBoxes.

Resizing comes first so the photometric work runs on the small image (192 px: ~10x fewer pixels).

Shift convention (the spec authors' bug was moving boxes the wrong way): a shift by (dx, dy) moves
image content from (x, y) to (x + dx, y + dy) and every box by +dx, +dy.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import torch
from torchvision import tv_tensors
from torchvision.transforms import v2
import torchvision.transforms.v2.functional as F

from agrinav.config import check

from .sample import IMAGENET_MEAN, IMAGENET_STD


@dataclasses.dataclass
class AugmentParams:
    """Augmentation settings (spec defaults)."""

    hflip_p: float = 0.5  # probability of a horizontal flip
    vflip_p: float = 0.5  # probability of a vertical flip
    shift_p: float = 0.5  # probability of a random shift (translation)
    shift_max_fraction: float = 0.1  # max |dx| / W and |dy| / H of a shift
    brightness: float = 0.3  # ColorJitter brightness factor range 1 +- this
    contrast: float = 0.3  # ColorJitter contrast factor range 1 +- this
    saturation: float = 0.3  # ColorJitter saturation factor range 1 +- this
    hue: float = 0.05  # ColorJitter hue shift range +- this (fraction of the hue circle)
    jitter_p: float = 1.0  # probability of applying the colour jitter
    blur_p: float = 0.2  # probability of a Gaussian blur
    blur_kernel: int = 5  # px, odd Gaussian kernel size
    blur_sigma_max: float = 1.5  # px, blur sigma drawn from [0.1, this]
    clahe_p: float = 0.2  # probability of CLAHE on the L channel
    clahe_clip_limit: float = 2.0  # CLAHE contrast clip limit (OpenCV clipLimit)
    clahe_tiles: int = 8  # CLAHE tile grid is tiles x tiles
    min_box_size_px: float = 1.0  # px; SanitizeBoundingBoxes drops boxes with a side below this

    def validate(self) -> None:
        for k in ("hflip_p", "vflip_p", "shift_p", "jitter_p", "blur_p", "clahe_p"):
            check(0.0 <= getattr(self, k) <= 1.0, k, "must be a probability in [0, 1]")
        check(0.0 <= self.shift_max_fraction < 1.0, "shift_max_fraction", "must be in [0, 1)")
        for k in ("brightness", "contrast", "saturation"):
            check(0.0 <= getattr(self, k) < 1.0, k, "must be in [0, 1)")
        check(0.0 <= self.hue <= 0.5, "hue", "must be in [0, 0.5]")
        check(self.blur_kernel >= 1 and self.blur_kernel % 2 == 1, "blur_kernel", "must be an odd integer >= 1")
        check(self.blur_sigma_max >= 0.1, "blur_sigma_max", "must be >= 0.1")
        check(self.clahe_clip_limit > 0, "clahe_clip_limit", "must be > 0")
        check(self.clahe_tiles >= 1, "clahe_tiles", "must be >= 1")
        check(self.min_box_size_px >= 0, "min_box_size_px", "must be >= 0")


def _is_image(inpt) -> bool:
    return isinstance(inpt, tv_tensors.Image) or (
        isinstance(inpt, torch.Tensor) and not isinstance(inpt, tv_tensors.TVTensor))


class Shift(v2.Transform):
    """Deterministic translation by (dx, dy) px: content at (x, y) moves to (x + dx, y + dy); boxes too.

    Uncovered pixels are filled with ``fill``. Built on ``F.affine`` (angle 0, scale 1).
    """

    def __init__(self, dx: float, dy: float, fill: float = 0.0):
        super().__init__()
        self.dx, self.dy, self.fill = float(dx), float(dy), fill

    def make_params(self, flat_inputs):
        return {"dx": self.dx, "dy": self.dy}

    def transform(self, inpt, params):
        if not (_is_image(inpt) or isinstance(inpt, (tv_tensors.BoundingBoxes, tv_tensors.Mask))):
            return inpt
        fill = [self.fill] if _is_image(inpt) else None
        return F.affine(inpt, angle=0.0, translate=[params["dx"], params["dy"]], scale=1.0, shear=[0.0, 0.0],
                        fill=fill)


class RandomShift(Shift):
    """With probability ``p``, shift by integer (dx, dy) with |dx| <= max_fraction * W, |dy| <= max_fraction * H."""

    def __init__(self, max_fraction: float = 0.1, p: float = 0.5, fill: float = 0.0):
        super().__init__(0.0, 0.0, fill)
        self.max_fraction, self.p = float(max_fraction), float(p)

    def make_params(self, flat_inputs):
        if torch.rand(1).item() >= self.p:
            return {"dx": 0.0, "dy": 0.0}
        h, w = v2.functional.get_size(next(x for x in flat_inputs if _is_image(x)))
        mx, my = self.max_fraction * w, self.max_fraction * h
        dx = float(torch.empty(1).uniform_(-mx, mx).round().item())
        dy = float(torch.empty(1).uniform_(-my, my).round().item())
        return {"dx": dx, "dy": dy}

    def transform(self, inpt, params):
        if params["dx"] == 0.0 and params["dy"] == 0.0:
            return inpt
        return super().transform(inpt, params)


def clahe_rgb(image: np.ndarray, clip_limit: float = 2.0, tiles: int = 8) -> np.ndarray:
    """CLAHE on the L channel of CIE L*a*b* (OpenCV), H x W x 3 uint8 RGB in and out."""
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB)
    cl = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(tiles), int(tiles)))
    lab[..., 0] = cl.apply(np.ascontiguousarray(lab[..., 0]))
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


class CLAHE(v2.Transform):
    """Contrast-limited adaptive histogram equalisation on L (v2-compatible; boxes pass unchanged).

    Works on uint8 [3, H, W] image tensors (place it before ToDtype).
    """

    def __init__(self, clip_limit: float = 2.0, tiles: int = 8, p: float = 1.0):
        super().__init__()
        self.clip_limit, self.tiles, self.p = clip_limit, tiles, p

    def make_params(self, flat_inputs):
        return {"apply": bool(torch.rand(1).item() < self.p)}

    def transform(self, inpt, params):
        if not params["apply"] or not _is_image(inpt):
            return inpt
        if inpt.dtype != torch.uint8 or inpt.ndim != 3 or inpt.shape[0] != 3:
            raise TypeError(f"CLAHE needs a uint8 [3, H, W] image, got {inpt.dtype} {tuple(inpt.shape)}")
        arr = inpt.permute(1, 2, 0).contiguous().numpy()
        out = torch.from_numpy(clahe_rgb(arr, self.clip_limit, self.tiles)).permute(2, 0, 1).contiguous()
        return tv_tensors.wrap(out, like=inpt) if isinstance(inpt, tv_tensors.Image) else out


def _size_hw(size) -> tuple[int, int]:
    if isinstance(size, int):
        return (size, size)
    h, w = size
    return (int(h), int(w))


def build_transforms(size, train: bool, augment: bool | None = None,
                     params: AugmentParams | None = None) -> v2.Compose:
    """The v2 pipeline for (tv_tensors.Image uint8, {"boxes": BoundingBoxes, "labels": ...}).

    ``size`` = int (square) or (h, w), e.g. 192, 512, (600, 1000). ``augment`` defaults to ``train``.
    ``train=True`` adds SanitizeBoundingBoxes at the end.
    """
    p = params or AugmentParams()
    p.validate()
    augment = train if augment is None else augment
    steps: list = [v2.Resize(_size_hw(size), antialias=True)]
    if augment:
        steps += [
            v2.RandomHorizontalFlip(p.hflip_p),
            v2.RandomVerticalFlip(p.vflip_p),
            RandomShift(p.shift_max_fraction, p.shift_p),
            v2.RandomApply([v2.ColorJitter(p.brightness, p.contrast, p.saturation, p.hue)], p=p.jitter_p),
            v2.RandomApply([v2.GaussianBlur(p.blur_kernel, sigma=(0.1, p.blur_sigma_max))], p=p.blur_p),
            CLAHE(p.clahe_clip_limit, p.clahe_tiles, p=p.clahe_p),
        ]
    steps += [v2.ToDtype(torch.float32, scale=True), v2.Normalize(list(IMAGENET_MEAN), list(IMAGENET_STD))]
    steps += ([v2.SanitizeBoundingBoxes(min_size=p.min_box_size_px, labels_getter=_per_box_tensors)] if train
              else [v2.ClampBoundingBoxes()])
    return v2.Compose(steps)


def _per_box_tensors(inputs) -> tuple:
    """The target's per-box tensors that SanitizeBoundingBoxes must filter with the boxes."""
    if isinstance(inputs, dict):
        target = inputs
    else:
        target = inputs[1] if isinstance(inputs, tuple) and len(inputs) > 1 else inputs[0]
    return tuple(target[k] for k in ("labels", "difficult") if k in target)


def denormalise(image: torch.Tensor) -> np.ndarray:
    """Inverse of the ImageNet normalisation: [3, H, W] float -> H x W x 3 uint8 RGB (for figures)."""
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    x = (image.detach().cpu().float() * std + mean).clamp(0, 1)
    return (x.permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
