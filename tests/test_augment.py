"""Augmentations move boxes with the pixels; TorchDetectionDataset / collate / sampler contract."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from torchvision import tv_tensors
from torchvision.transforms import v2

from agrinav.config import ConfigError
from agrinav.perception.data import (IMAGENET_MEAN, IMAGENET_STD, DetectionDataset, Sample, TorchDetectionDataset,
                                     collate, oversample_sampler)
from agrinav.perception.data.augment import (CLAHE, AugmentParams, RandomShift, Shift, build_transforms,
                                             denormalise)


def _img(h=100, w=100):
    return tv_tensors.Image(torch.zeros(3, h, w, dtype=torch.uint8))


def _boxes(b, h=100, w=100):
    return tv_tensors.BoundingBoxes(torch.tensor(b, dtype=torch.float32).reshape(-1, 4), format="XYXY",
                                    canvas_size=(h, w))


def test_hflip_box_known_values():
    img, tgt = v2.RandomHorizontalFlip(p=1.0)(_img(), {"boxes": _boxes([10, 20, 30, 40]), "labels": torch.tensor([1])})
    assert tgt["boxes"].tolist() == [[70.0, 20.0, 90.0, 40.0]]


def test_vflip_box_known_values():
    img, tgt = v2.RandomVerticalFlip(p=1.0)(_img(), {"boxes": _boxes([10, 20, 30, 40]), "labels": torch.tensor([1])})
    assert tgt["boxes"].tolist() == [[10.0, 60.0, 30.0, 80.0]]


def test_shift_moves_box_and_content_the_same_way():
    img = _img()
    img[:, 30, 20] = 255  # bright pixel at (x=20, y=30), inside the box
    out, tgt = Shift(5, 7)(img, {"boxes": _boxes([10, 20, 30, 40]), "labels": torch.tensor([2])})
    assert tgt["boxes"].tolist() == [[15.0, 27.0, 35.0, 47.0]]
    ys, xs = torch.nonzero(out[0] == 255, as_tuple=True)
    assert (xs.tolist(), ys.tolist()) == ([25], [37])


def test_negative_shift_and_sanitize_drops_box_that_left():
    t = v2.Compose([Shift(-50, 0), v2.SanitizeBoundingBoxes()])
    _, tgt = t(_img(), {"boxes": _boxes([[10, 20, 30, 40], [60, 10, 90, 20]]), "labels": torch.tensor([1, 2])})
    assert tgt["boxes"].tolist() == [[10.0, 10.0, 40.0, 20.0]]
    assert tgt["labels"].tolist() == [2]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), x=st.integers(5, 60), y=st.integers(5, 60), w=st.integers(4, 30),
       h=st.integers(4, 30))
def test_random_shift_keeps_bright_block_inside_its_box(seed, x, y, w, h):
    torch.manual_seed(seed)
    img = _img()
    img[:, y:y + h, x:x + w] = 255
    out, tgt = RandomShift(0.2, p=1.0)(img, {"boxes": _boxes([x, y, x + w, y + h]), "labels": torch.tensor([1])})
    ys, xs = torch.nonzero(out[0] == 255, as_tuple=True)
    b = tgt["boxes"][0].tolist()
    if len(xs):
        assert [xs.min().item(), ys.min().item(), xs.max().item() + 1, ys.max().item() + 1] == pytest.approx(b)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_full_train_pipeline_boxes_follow_pixels(seed):
    torch.manual_seed(seed)
    img = tv_tensors.Image(torch.full((3, 120, 160), 20, dtype=torch.uint8))
    img[:, 40:80, 50:90] = 250  # bright block = the box
    t = build_transforms(96, train=True, params=AugmentParams(shift_p=1.0, blur_p=0.5, clahe_p=0.5))
    out, tgt = t(img, {"boxes": _boxes([50, 40, 90, 80], 120, 160), "labels": torch.tensor([2])})
    assert out.shape == (3, 96, 96) and out.dtype == torch.float32
    if len(tgt["boxes"]) == 0:
        return  # shifted out of the image and sanitised away
    rgb = denormalise(out).astype(np.float32).mean(axis=2)
    bright = rgb > (rgb.max() + rgb.min()) / 2
    ys, xs = np.nonzero(bright)
    x1, y1, x2, y2 = tgt["boxes"][0].tolist()
    # the centre of the bright block is inside the transformed box, and the two agree closely
    assert x1 <= xs.mean() <= x2 and y1 <= ys.mean() <= y2
    bb = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    inter = max(0, min(x2, bb[2]) - max(x1, bb[0])) * max(0, min(y2, bb[3]) - max(y1, bb[1]))
    union = (x2 - x1) * (y2 - y1) + (bb[2] - bb[0]) * (bb[3] - bb[1]) - inter
    assert inter / union > 0.7


def test_resize_scales_boxes():
    t = build_transforms((50, 100), train=False)
    img = tv_tensors.Image(torch.zeros(3, 100, 200, dtype=torch.uint8))
    _, tgt = t(img, {"boxes": _boxes([20, 10, 60, 50], 100, 200), "labels": torch.tensor([1])})
    assert tgt["boxes"].tolist() == [[10.0, 5.0, 30.0, 25.0]]


def test_clahe_changes_contrast_not_boxes():
    torch.manual_seed(0)
    base = torch.linspace(100, 130, 64).repeat(64, 1)
    img = tv_tensors.Image(torch.stack([base * 0.8, base, base * 0.6]).to(torch.uint8))
    out, tgt = CLAHE(clip_limit=4.0, p=1.0)(img, {"boxes": _boxes([1, 2, 30, 40], 64, 64), "labels": torch.tensor([1])})
    assert out.dtype == torch.uint8 and out.shape == img.shape and isinstance(out, tv_tensors.Image)
    assert out[1].float().std() > img[1].float().std() * 1.15  # luminance contrast stretched
    assert tgt["boxes"].tolist() == [[1.0, 2.0, 30.0, 40.0]]


def test_augment_params_validate():
    with pytest.raises(ConfigError) as e:
        AugmentParams(hflip_p=1.5).validate()
    assert e.value.key == "hflip_p"
    with pytest.raises(ConfigError):
        AugmentParams(blur_kernel=4).validate()


def _toy_dataset(n=6, h=80, w=120):
    rng = np.random.default_rng(0)
    samples = []
    for i in range(n):
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        labels = [1, 2] if i % 2 else [1]
        boxes = [[10, 10, 40, 50], [60, 20, 100, 70]][: len(labels)]
        samples.append(Sample(f"t{i}", None, img, w, h, np.array(boxes, np.float32), np.array(labels)))
    return DetectionDataset(samples, name="toy")


def test_torch_dataset_contract_eval_and_weeddet_size():
    ds = _toy_dataset()
    td = TorchDetectionDataset(ds, size=(600, 1000), train=False)
    img, tgt = td[1]
    assert img.shape == (3, 600, 1000) and img.dtype == torch.float32
    assert type(img) is torch.Tensor and type(tgt["boxes"]) is torch.Tensor
    assert tgt["labels"].dtype == torch.int64 and tgt["labels"].tolist() == [1, 2]
    sx, sy = 1000 / 120, 600 / 80
    expect = np.array([[10 * sx, 10 * sy, 40 * sx, 50 * sy], [60 * sx, 20 * sy, 100 * sx, 70 * sy]])
    assert np.allclose(tgt["boxes"].numpy(), expect, rtol=1e-5)
    assert tgt["image_id"] == "t1" and tgt["orig_size"] == (80, 120)
    # ImageNet normalisation: a known pixel
    td2 = TorchDetectionDataset(ds, size=(80, 120), train=False)
    x, _ = td2[0]
    raw = ds.load_image(0)[5, 7] / 255.0
    assert x[:, 5, 7].numpy() == pytest.approx((raw - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD), abs=1e-5)


def test_torch_dataset_train_and_collate():
    torch.manual_seed(0)
    td = TorchDetectionDataset(_toy_dataset(), size=64, train=True)
    imgs, tgts = collate([td[i] for i in range(4)])
    assert imgs.shape == (4, 3, 64, 64) and len(tgts) == 4
    for t in tgts:
        b = t["boxes"]
        assert b.shape[1] == 4 and len(b) == len(t["labels"])
        assert torch.all(b >= 0) and torch.all(b <= 64) and torch.all(b[:, 2:] > b[:, :2])


def test_oversample_sampler_weights_weed_images_five_times():
    ds = _toy_dataset(10)  # odd indices contain a weed
    s = oversample_sampler(ds, weed_factor=5.0, seed=1, num_samples=20000)
    idx = np.fromiter(iter(s), dtype=np.int64)
    has_weed = np.array([ds[i].has_weed for i in range(len(ds))])
    ratio = np.mean(has_weed[idx]) / np.mean(~has_weed[idx])
    assert 4.5 < ratio < 5.5
    assert list(iter(oversample_sampler(ds, seed=3))) == list(iter(oversample_sampler(ds, seed=3)))
    with pytest.raises(ValueError):
        oversample_sampler(ds, weed_factor=0)


def test_sanitize_keeps_difficult_flags_with_their_boxes():
    """When a shift pushes a box out, its label and its difficult flag go with it."""
    img = _img()
    target = {"boxes": _boxes([[2, 2, 20, 20], [60, 60, 90, 90], [70, 10, 95, 30]]),
              "labels": torch.tensor([1, 2, 1]), "difficult": torch.tensor([False, True, False])}
    t = v2.Compose([Shift(-50, 0), v2.SanitizeBoundingBoxes(labels_getter=build_transforms(100, train=True)
                                                             .transforms[-1].labels_getter)])
    _, out = t(img, target)
    assert out["labels"].tolist() == [2, 1] and out["difficult"].tolist() == [True, False]
    ds = DetectionDataset([Sample("a", None, np.zeros((100, 100, 3), np.uint8), 100, 100,
                                  np.array([[2, 2, 20, 20], [60, 60, 90, 90]], np.float32), np.array([1, 2]),
                                  difficult=np.array([False, True]))])
    _, tg = TorchDetectionDataset(ds, size=50, train=True, augment=False)[0]
    assert tg["difficult"].tolist() == [False, True] and tg["labels"].tolist() == [1, 2]
