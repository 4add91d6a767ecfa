"""Synthetic paddy generator, ExGR baseline and the pycocotools AP helper."""

import numpy as np
import pytest

from agrinav.config import ConfigError
from agrinav.perception.data import read_voc, write_voc
from agrinav.perception.data.exgr import (ExGRBaselineParams, coco_evaluate, colour_separability, detect_image, exg,
                                          exgr, exgr_baseline, vegetation_mask)
from agrinav.perception.data.synthetic import (PinholeCamera, SyntheticPaddyParams, _render, difficult_boxes, generate,
                                               render_image, save_mosaic, tight_box)


@pytest.fixture(scope="module")
def mixed():
    return generate(11, 40, size=128)


def test_same_seed_same_images_and_index_independent_of_count():
    a = generate(5, 3, size=64)
    b = generate(5, 3, size=64)
    for x, y in zip(a, b):
        assert np.array_equal(x.image, y.image) and np.array_equal(x.boxes, y.boxes)
        assert np.array_equal(x.labels, y.labels) and x.meta == y.meta
    c = generate(5, 1, size=64, start=2)
    assert np.array_equal(c[0].image, a[2].image)
    assert not np.array_equal(generate(6, 1, size=64)[0].image, a[0].image)


def test_boxes_labels_and_meta(mixed):
    p = SyntheticPaddyParams()
    labels = np.concatenate([s.labels for s in mixed])
    assert set(labels.tolist()) == {1, 2}
    assert np.sum(labels == 1) > np.sum(labels == 2) > 0
    for s in mixed:
        assert s.image.shape == (128, 128, 3) and s.image.dtype == np.uint8 and s.path is None
        b = s.boxes
        assert np.all(b[:, :2] >= 0) and np.all(b[:, 2:] <= 128)
        assert np.all(b[:, 2:] - b[:, :2] >= p.min_box_px)
        assert len(s.meta["box_kinds"]) == len(s.labels)
        assert all((k == "rice") == (lab == 1) for k, lab in zip(s.meta["box_kinds"], s.labels))
        for key in ("view", "lighting", "growth_stage", "camera_height_m", "camera_angle_deg", "background"):
            assert key in s.meta
    views = {s.meta["view"] for s in mixed}
    assert views == {"top", "oblique"}
    kinds = {k for s in mixed for k in s.meta["box_kinds"]}
    assert kinds == {"rice", "broadleaf", "sedge", "grass"}
    assert {s.meta["view"] for s in generate(1, 4, 64, view="oblique")} == {"oblique"}


def test_tight_box_of_drawn_polygon():
    sq = np.array([[10.0, 12.0], [30.0, 12.0], [30.0, 25.0], [10.0, 25.0]])
    x0, y0, col, alpha = _render([(sq, np.array([0.0, 200.0, 0.0]))], 64, 64)
    box = tight_box(x0, y0, alpha)
    assert np.allclose(box, [10, 12, 30, 25], atol=1)  # OpenCV's anti-aliased edge adds <= 1 px
    full = np.zeros((64, 64), np.uint8)
    full[y0:y0 + alpha.shape[0], x0:x0 + alpha.shape[1]] = alpha
    drawn = full > 64
    inside = np.zeros_like(drawn)
    inside[box[1]:box[3], box[0]:box[2]] = True
    assert not np.any(drawn & ~inside)  # nothing drawn outside the box
    assert drawn[box[1]].any() and drawn[box[3] - 1].any() and drawn[:, box[0]].any() and drawn[:, box[2] - 1].any()
    # clipped at the image border
    x0, y0, col, alpha = _render([(sq - 15.0, np.array([0.0, 200.0, 0.0]))], 64, 64)
    assert tight_box(x0, y0, alpha)[:2] == [0, 0] and np.allclose(tight_box(x0, y0, alpha)[2:], [15, 10], atol=1)
    assert _render([(sq + 100.0, np.zeros(3))], 64, 64) is None


def test_plants_are_drawn_inside_their_boxes():
    p = SyntheticPaddyParams(blur_p=0, motion_blur_p=0, jpeg_p=0, noise_sigma=(0.0, 0.0), flooded_p=0.0,
                             straw_p=0.0, lighting_p=(1, 0, 0, 0, 0), boom_shadow_p=0.0)
    ds = generate(2, 6, size=96, params=p)
    for s in ds:
        mask, _ = vegetation_mask(s.image)
        covered = np.zeros(mask.shape, bool)
        for b in s.boxes.astype(int):
            covered[b[1]:b[3], b[0]:b[2]] = True
        # on muddy soil with no clutter, (nearly) all vegetation pixels lie in some box
        assert mask.sum() > 0 and (mask & ~covered).sum() <= 0.02 * mask.sum()


def test_pinhole_camera_projects_ground_back():
    cam = PinholeCamera(200, 100, 60.0, 1.2, 60.0)
    u, v = np.array([20.0, 100.0, 180.0]), np.array([10.0, 50.0, 95.0])
    X, Z, t, _ = cam.ground(u, v)
    uv, zc = cam.project(np.stack([X, np.zeros(3), Z], axis=1))
    assert np.allclose(uv, np.stack([u, v], axis=1), atol=1e-6)
    top = PinholeCamera(100, 100, 60.0, 1.0, 90.0)
    uv, _ = top.project(np.array([[0.0, 0.0, 0.2]]))  # ahead of the camera -> upper half, centred
    assert uv[0, 0] == pytest.approx(50.0) and uv[0, 1] < 50.0


def test_green_clutter_is_not_labelled():
    p = SyntheticPaddyParams(rice=False, weed_free_p=1.0, flooded_p=1.0, duckweed_p=1.0, algae_p=1.0)
    ds = generate(4, 6, size=128, params=p)
    assert all(len(s.boxes) == 0 for s in ds)
    det = exgr_baseline(ds)
    assert sum(len(d["boxes"]) for d in det) > 0  # the colour index does see green blobs there


def test_colour_alone_does_not_separate_rice_from_weed(mixed):
    r = colour_separability(mixed)
    assert r["boxes"]["weed"] >= 20
    assert r["auc"] < 0.85


def test_write_voc_export_round_trip(tmp_path):
    ds = generate(8, 3, size=64)
    write_voc(ds, tmp_path)
    back = read_voc(tmp_path, params=None)
    by_id = {s.image_id: s for s in back}
    for s in ds:
        if len(s.boxes) == 0:
            continue
        b = by_id[s.image_id]
        assert np.array_equal(b.boxes, s.boxes) and np.array_equal(b.labels, s.labels)
        assert np.array_equal(back.load_image(back.samples.index(b)), s.image)
        assert b.meta["view"] == s.meta["view"]


def test_save_mosaic(tmp_path):
    out = save_mosaic(generate(1, 3, size=64), tmp_path / "m.png", n=3, cols=2, tile=64)
    from PIL import Image

    assert Image.open(out).size == (2 * 68 + 4, 2 * 68 + 4)


def test_params_validate_and_bad_view():
    with pytest.raises(ConfigError) as e:
        SyntheticPaddyParams(flooded_p=2.0).validate()
    assert e.value.key == "flooded_p"
    with pytest.raises(ConfigError):
        SyntheticPaddyParams(row_spacing_m=(0.4, 0.3)).validate()
    with pytest.raises(ValueError):
        render_image(0, 0, 64, view="sideways")


def test_colour_indices_known_pixel():
    px = np.array([[[51, 153, 25]]], np.uint8)  # (0.2, 0.6, 0.098)
    r, g, b = 51 / 255, 153 / 255, 25 / 255
    assert exgr(px)[0, 0] == pytest.approx(3 * g - 2.4 * r - b, abs=1e-6)
    assert exg(px)[0, 0] == pytest.approx(2 * g - r - b, abs=1e-6)


def test_exgr_baseline_on_hand_made_image():
    img = np.full((100, 100, 3), (110, 80, 60), np.uint8)  # brown soil
    img[10:30, 20:50] = (40, 160, 30)
    img[60:90, 60:80] = (50, 170, 40)
    d = detect_image(img, params=ExGRBaselineParams(close_frac=0.0))
    assert sorted(d["boxes"].tolist()) == [[20, 10, 50, 30], [60, 60, 80, 90]]
    assert d["labels"].tolist() == [2, 2] and np.all((d["scores"] > 0) & (d["scores"] < 1))
    # row mode: a blob on a row line is rice, one between rows is weed
    meta = {"view": "top", "rows_px": [[[35, 0], [35, 100]], [[135, 0], [135, 100]], [[-65, 0], [-65, 100]]]}
    d = detect_image(img, meta, mode="row", params=ExGRBaselineParams(close_frac=0.0))
    lab = {tuple(b): l for b, l in zip(d["boxes"].tolist(), d["labels"].tolist())}
    assert lab[(20, 10, 50, 30)] == 1 and lab[(60, 60, 80, 90)] == 2


def test_coco_evaluate(mixed):
    sub = mixed.subset(range(10))
    perfect = [{"boxes": s.boxes, "scores": np.ones(len(s.boxes)), "labels": s.labels} for s in sub]
    r = coco_evaluate(sub, perfect)
    assert r["AP50"]["rice"] == pytest.approx(1.0) and r["AP50"]["weed"] == pytest.approx(1.0)
    assert r["mAP"] == pytest.approx(1.0)
    # every box moved far away: IoU 0 -> AP 0
    moved = [{"boxes": s.boxes + 500.0, "scores": np.ones(len(s.boxes)), "labels": s.labels} for s in sub]
    assert coco_evaluate(sub, moved)["AP50"]["rice"] == pytest.approx(0.0)
    # swapped labels -> AP 0; no detections -> 0; predictions on a 2x resized input are scaled back
    swapped = [{**d, "labels": 3 - d["labels"]} for d in perfect]
    assert coco_evaluate(sub, swapped)["AP50"]["weed"] < 0.05  # only chance overlaps of dense plants
    empty = [{"boxes": np.zeros((0, 4)), "scores": np.zeros(0), "labels": np.zeros(0, np.int64)} for _ in sub]
    assert coco_evaluate(sub, empty)["AP50"]["rice"] == 0.0
    big = [{**d, "boxes": d["boxes"] * 2} for d in perfect]
    assert coco_evaluate(sub, big, scale=[(2.0, 2.0)] * len(sub))["AP50"]["rice"] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        coco_evaluate(sub, perfect[:3])


def test_difficult_rule_on_handmade_meta():
    meta = {"box_base_px": [[10.0, 10.0], [-3.0, 50.0], [50.0, 64.0], [30.0, 30.0], [30.0, 30.0]],
            "box_occlusion": [0.0, 0.0, 0.1, 0.75, 0.5]}
    assert difficult_boxes(meta, 64, 64).tolist() == [False, True, True, True, False]
    keep_edge = SyntheticPaddyParams(difficult_base_outside=False, difficult_occlusion=0.5)
    assert difficult_boxes(meta, 64, 64, keep_edge).tolist() == [False, False, False, True, True]
    with pytest.raises(ConfigError):
        SyntheticPaddyParams(difficult_occlusion=0.0).validate()


def test_truncation_occlusion_and_difficult_flags_of_generated_boxes(mixed):
    n_hard = 0
    for s in mixed:
        k = len(s.labels)
        for key in ("box_truncation", "box_occlusion", "box_base_px"):
            assert len(s.meta[key]) == k, key
        tr, oc = np.asarray(s.meta["box_truncation"]), np.asarray(s.meta["box_occlusion"])
        assert np.all((tr >= 0) & (tr <= 1)) and np.all((oc >= 0) & (oc <= 1))
        assert np.array_equal(s.difficult, difficult_boxes(s.meta, s.width, s.height))
        base = np.asarray(s.meta["box_base_px"]).reshape(-1, 2)
        outside = (base[:, 0] < 0) | (base[:, 0] >= s.width) | (base[:, 1] < 0) | (base[:, 1] >= s.height)
        assert np.all(tr[outside] > 0)  # a plant whose base is out of view is cut by the border
        n_hard += int(s.difficult.sum())
    total = sum(len(s.labels) for s in mixed)
    assert 0 < n_hard < 0.3 * total


def test_dense_hills_hide_each_other_more():
    def mean_occlusion(spacing):
        p = SyntheticPaddyParams(hill_spacing_m=(spacing, spacing), row_spacing_m=(spacing, spacing), weed_free_p=1.0)
        ds = generate(9, 6, size=96, view="top", params=p)
        return float(np.mean(np.concatenate([s.meta["box_occlusion"] for s in ds])))
    assert mean_occlusion(0.06) > mean_occlusion(0.3) + 0.1
