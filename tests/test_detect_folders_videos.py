"""``agrinav detect`` on folders of images and on videos: which frames run, what their outputs are
called, and that a bad file still stops the command before it writes anything."""

import json

import numpy as np
import pytest
from PIL import Image

from agrinav.perception import cli
from agrinav.perception.detect import Frame, expand_inputs, video_frames

cv2 = pytest.importorskip("cv2")
pytest.importorskip("torch")


def _video(path, n=7, size=(64, 48), fps=10.0):
    """An MJPEG .avi whose frame k is filled with grey level 30 k (so a frame's index can be read back)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert w.isOpened()
    for k in range(n):
        w.write(np.full((size[1], size[0], 3), 30 * k, np.uint8))
    w.release()
    return path


def _png(path, size=(40, 32)):
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return path


def test_video_frames_yields_every_nth_frame_with_its_index_and_time(tmp_path):
    v = _video(tmp_path / "row.avi", n=7)
    got = list(video_frames(v, every=3))
    assert [f.index for f, _ in got] == [0, 3, 6]
    assert [f.time_s for f, _ in got] == pytest.approx([0.0, 0.3, 0.6])
    assert [f.stem for f, _ in got] == ["row_f000000", "row_f000003", "row_f000006"]
    assert got[1][0].name == f"{v}#3"
    for f, img in got:  # RGB uint8 of the frame written (MJPEG is lossy: a few grey levels)
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert abs(float(img.mean()) - 30 * f.index) < 4


def test_a_folder_expands_to_its_image_files_sorted_and_not_its_subfolders(tmp_path):
    d = tmp_path / "frames"
    (d / "sub").mkdir(parents=True)
    for name in ("b.png", "a.PNG", "c.jpg"):
        _png(d / name) if not name.endswith(".jpg") else Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(d / name)
    _png(d / "sub" / "z.png")
    (d / "notes.txt").write_text("not an image")
    (d / "calib.pdf").write_bytes(b"%PDF-1.4")  # PIL registers .pdf (save only): not a photo to detect on
    (d / "cal.h5").write_bytes(b"\x89HDF")
    assert [p.name for p in expand_inputs([d])] == ["a.PNG", "b.png", "c.jpg"]
    assert Frame(d / "a.PNG").stem == "a" and Frame(d / "a.PNG").name == str(d / "a.PNG")


def test_detect_runs_a_folder_and_a_video_and_names_each_frame(tiny_model, tmp_path, capsys):
    d = tmp_path / "frames"
    d.mkdir()
    _png(d / "f1.png")
    _png(d / "f2.png")
    v = _video(tmp_path / "pass.avi", n=5)
    out = tmp_path / "out"
    assert cli.main(["detect", str(d), str(v), "--every", "2", "--model", str(tiny_model), "--out", str(out),
                     "--voc", "--quiet"]) == 0
    doc = json.loads((out / "detections.json").read_text())
    assert [e["image"] for e in doc] == [str(d / "f1.png"), str(d / "f2.png"), f"{v}#0", f"{v}#2", f"{v}#4"]
    assert [e.get("frame") for e in doc] == [None, None, 0, 2, 4]
    assert doc[3]["video"] == str(v) and doc[3]["time_s"] == pytest.approx(0.2)
    assert doc[2]["outputs"] == ["pass_f000000.json", "pass_f000000_det.png"]
    for e in doc:
        assert all((out / f).is_file() for f in e["outputs"])
    assert sorted(p.name for p in (out / "voc" / "annotations").iterdir()) == [
        "f1.xml", "f2.xml", "pass_f000000.xml", "pass_f000002.xml", "pass_f000004.xml"]
    with Image.open(out / "voc" / "images" / "pass_f000004.png") as im:
        assert im.size == (64, 48)
    assert f"{v}#4:" in capsys.readouterr().out


def test_a_bad_video_stops_detect_before_it_writes_unless_skipped(tiny_model, tmp_path, capsys):
    good = _png(tmp_path / "good.png")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video" * 50)
    out = tmp_path / "out"
    assert cli.main(["detect", str(good), str(bad), "--model", str(tiny_model), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "broken.mp4: cannot open the video" in err and "Traceback" not in err
    assert not out.exists()
    assert cli.main(["detect", str(good), str(bad), "--model", str(tiny_model), "--out", str(out), "-q",
                     "--skip-bad"]) == 0
    assert [s["image"] for s in json.loads((out / "skipped.json").read_text())] == [str(bad)]
    assert [e["image"] for e in json.loads((out / "detections.json").read_text())] == [str(good)]


def test_detect_refuses_a_missing_path_and_every_below_one(tiny_model, tmp_path, capsys):
    assert cli.main(["detect", str(tmp_path / "nope.mp4"), "--model", str(tiny_model),
                     "--out", str(tmp_path / "o")]) == 2
    assert "nope.mp4: no such image, video or folder" in capsys.readouterr().err
    good = _png(tmp_path / "g.png")
    assert cli.main(["detect", str(tmp_path / "nope.png"), str(good), "--model", str(tiny_model),
                     "--out", str(tmp_path / "o"), "--skip-bad", "-q"]) == 0  # skipped as an unreadable image
    assert "no such image" in json.loads((tmp_path / "o" / "skipped.json").read_text())[0]["problem"]
    with pytest.raises(SystemExit) as e:
        cli.main(["detect", str(_png(tmp_path / "a.png")), "--every", "0"])
    assert e.value.code == 2 and "--every must be >= 1" in capsys.readouterr().err


def test_exif_orient_turns_a_sideways_phone_photo_before_detecting(tiny_model, tmp_path):
    """A JPEG stored 80 x 40 with EXIF orientation 6 (shown turned, 40 x 80): by default detected as stored;
    with --exif-orient as shown, the entry, the annotated image and the VOC copy all 40 x 80."""
    exif = Image.Exif()
    exif[0x0112] = 6
    src = tmp_path / "phone.jpg"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (40, 80, 3), dtype=np.uint8)).save(src, exif=exif)
    for flag, size in (([], (80, 40)), (["--exif-orient"], (40, 80))):
        out = tmp_path / ("turned" if flag else "stored")
        assert cli.main(["detect", str(src), "--model", str(tiny_model), "--out", str(out), "--voc", "-q", *flag]) == 0
        e = json.loads((out / "detections.json").read_text())[0]
        assert (e["width"], e["height"]) == size and e.get("exif_orient", False) == bool(flag)
        for f in (out / e["outputs"][1], out / "voc" / "images" / "phone.png"):
            with Image.open(f) as im:
                assert im.size == size
