"""Bad or unusual input to ``agrinav detect`` / ``agrinav export`` (and the loaders behind them): one line
naming the file or option and the problem, exit status 2, never a traceback; no code in a model file
runs; no output overwrites another or an input; a broken model does not pass the export check."""

import json
import os
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from agrinav.perception import cli

torch = pytest.importorskip("torch")


def _png(path, size=(48, 48)):
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return path


class _Payload:
    """Unpickling this runs os.system: the classic malicious checkpoint."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickled_payload_given_as_model_is_refused_without_running(tmp_path, capsys):
    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil.pt"
    torch.save({"model": _Payload(marker), "config": {}}, evil)
    img = _png(tmp_path / "a.png")
    assert cli.main(["detect", str(img), "--model", str(evil), "--out", str(tmp_path / "d")]) == 2
    assert "not a model file" in capsys.readouterr().err
    assert not marker.exists()  # the old fallback unpickled with weights_only=False and ran it
    from agrinav.perception.train import load_checkpoint

    with pytest.raises(Exception):
        load_checkpoint(evil)
    assert not marker.exists()
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"model": _Payload(marker)}, run / "last.pt")
    cfg = tmp_path / "c.yaml"
    from test_train import write_tiny

    write_tiny(cfg)
    assert cli.main(["train", "--config", str(cfg), "--out", str(run), "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"--resume: {run / 'last.pt'}: cannot read the checkpoint" in err and "Traceback" not in err
    assert not marker.exists()


def test_a_real_training_checkpoint_still_loads_for_detection(tmp_path):
    """last.pt (numpy RNG state inside) loads through the restricted loader, as detect and resume use it."""
    from agrinav.perception.detect import load_detector
    from test_train import tiny_cfg
    from agrinav.perception.train import train

    train(tiny_cfg(epochs=1, max_iters_per_epoch=1), tmp_path / "run")
    det = load_detector(tmp_path / "run" / "last.pt")
    assert det.predict(np.zeros((40, 40, 3), np.uint8))["boxes"].shape[1] == 4


def _bomb_png(path, w=20000, h=20000):
    """A PNG whose header claims w x h px (over PIL's decompression-bomb limit) in a few bytes."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + chunk(b"IEND", b""))
    return path


def test_an_image_over_the_pixel_limit_is_a_bad_image_not_a_crash(tiny_model, tmp_path, capsys):
    bomb = _bomb_png(tmp_path / "bomb.png")
    good = _png(tmp_path / "good.png")
    assert cli.main(["detect", str(bomb), "--model", str(tiny_model), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "bomb.png: cannot decode image" in err and "Traceback" not in err
    assert cli.main(["detect", str(bomb), str(good), "--model", str(tiny_model), "--out", str(tmp_path / "e"),
                     "--skip-bad"]) == 0
    assert [d["image"] for d in json.loads((tmp_path / "e" / "detections.json").read_text())] == [str(good)]
    from agrinav.perception.data import DatasetError
    from agrinav.perception.data.sample import read_image_rgb

    with pytest.raises(DatasetError, match="bomb.png"):  # training and evaluation read images this way
        read_image_rgb(bomb)


def test_detect_out_that_cannot_be_a_folder_is_refused_before_loading(tiny_model, tmp_path, capsys):
    img = _png(tmp_path / "a.png")
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    for out in (blocker, blocker / "sub"):
        assert cli.main(["detect", str(img), "--model", str(tiny_model), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"--out: {out}: {blocker} exists and is not a directory" in err and "Traceback" not in err
    os.chmod(tmp_path, 0o555)
    try:
        if os.access(tmp_path, os.W_OK):  # root ignores the mode: nothing to check
            return
        assert cli.main(["detect", str(img), "--model", str(tiny_model), "--out", str(tmp_path / "new")]) == 2
        assert "cannot write" in capsys.readouterr().err
    finally:
        os.chmod(tmp_path, 0o755)


def test_directories_are_named_as_directories(tiny_model, tmp_path, capsys):
    (tmp_path / "pics").mkdir()
    (tmp_path / "m.pt").mkdir()
    (tmp_path / "m.onnx").mkdir()
    img = _png(tmp_path / "a.png")
    assert cli.main(["detect", str(tmp_path / "pics"), "--model", str(tiny_model), "--out", str(tmp_path / "d")]) == 2
    assert "pics: the folder holds no image file" in capsys.readouterr().err
    for m in ("m.pt", "m.onnx"):
        assert cli.main(["detect", str(img), "--model", str(tmp_path / m), "--out", str(tmp_path / "d")]) == 2
        assert f"{m}: is a directory" in capsys.readouterr().err


def test_outputs_never_overwrite_the_skip_list_or_an_input(tiny_model, tmp_path, capsys):
    src = tmp_path / "imgs"
    src.mkdir()
    named_skipped = _png(src / "skipped.png")
    a = _png(src / "a.png")
    a_det = _png(src / "a_det.png", (40, 40))
    before = a_det.read_bytes()
    zero = src / "zero.png"
    zero.write_bytes(b"")
    z = src / "z.png"
    _png(z)
    z_det = src / "z_det.png"  # unreadable, so skipped: still an input that z's picture must not replace
    z_det.write_bytes(b"not a png")
    assert cli.main(["detect", str(named_skipped), str(zero), str(a), str(a_det), str(z), str(z_det),
                     "--model", str(tiny_model), "--out", str(src), "--skip-bad"]) == 0
    assert z_det.read_bytes() == b"not a png"
    assert [s["image"] for s in json.loads((src / "skipped.json").read_text())] == [str(zero), str(z_det)]
    docs = {d["image"]: d["outputs"] for d in json.loads((src / "detections.json").read_text())}
    assert docs[str(named_skipped)] == ["skipped_2.json", "skipped_2_det.png"]
    assert docs[str(a)] == ["a_2.json", "a_2_det.png"]  # a_det.png is an input: a's picture goes elsewhere
    assert a_det.read_bytes() == before


def _onnx_with_meta(tmp_path, tiny_model, name, edit):
    import onnx

    from agrinav.perception.detect import load_detector
    from agrinav.perception.export import export_onnx

    det = load_detector(tiny_model)
    p = tmp_path / name
    export_onnx(det.model, p, 64, det.meta)
    proto = onnx.load(str(p))
    entry = proto.metadata_props[0]
    entry.value = edit(entry.value)
    onnx.save(proto, str(p))
    return p


@pytest.mark.parametrize("edit, needle", [
    (lambda v: "{not json", "bad agrinav metadata (JSONDecodeError"),
    (lambda v: json.dumps({k: x for k, x in json.loads(v).items() if k != "model_name"}), "bad agrinav metadata (KeyError"),
])
def test_broken_onnx_metadata_is_named(tiny_model, tmp_path, capsys, edit, needle):
    p = _onnx_with_meta(tmp_path, tiny_model, "b.onnx", edit)
    img = _png(tmp_path / "a.png")
    assert cli.main(["detect", str(img), "--model", str(p), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_an_onnx_graph_that_does_not_match_its_metadata_is_named(tiny_model, tmp_path, capsys):
    """Metadata saying 96 px on a graph exported at 64 px: onnxruntime's shape error becomes one line."""
    def to96(v):
        m = json.loads(v)
        m["input_size"] = m["model_config"]["input_size"] = 96
        return json.dumps(m)

    import onnxruntime as ort

    p = _onnx_with_meta(tmp_path, tiny_model, "w.onnx", to96)
    if ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).get_inputs()[0].shape[-1] != 64:
        pytest.skip("this exporter wrote a size-free graph: no mismatch to find")
    from agrinav.perception.detect import DetectError, load_detector

    with pytest.raises(DetectError, match="w.onnx: the graph takes 64x64 px inputs but its metadata says 96x96"):
        load_detector(p)  # at load, so that the spraying node does not start and then drop every frame


def test_an_upper_case_onnx_suffix_is_read_as_onnx(tiny_model, tmp_path):
    from agrinav.perception.detect import load_detector

    p = _onnx_with_meta(tmp_path, tiny_model, "UP.ONNX", lambda v: v)
    assert load_detector(p).session is not None


@pytest.mark.parametrize("extra, needle", [
    (["--out", "{tmp}/m.bin", "--int8"], "--out: {tmp}/m.bin: must end in .onnx"),
    (["--out", "{tmp}/f/x.onnx"], "--out: {tmp}/f/x.onnx: {tmp}/f exists and is not a directory"),
    (["--out", "{tmp}/d.onnx"], "--out: {tmp}/d.onnx: is a directory"),
    (["--calib", "synthetic:1:2"], "--calib: applies only to --int8 with --int8-mode static"),
    (["--int8", "--int8-mode", "dynamic", "--calib", "synthetic:1:2"], "--calib: applies only to --int8"),
    (["--eval-set", "synthetic:1:2"], "--eval-set: applies only to --int8"),
    (["--int8", "--calib", "voc:{tmp}/nowhere"], "--calib: {tmp}/nowhere: no such VOC folder"),
    (["--int8", "--eval-set", "foo"], "--eval-set: dataset spec 'foo' must look like"),
    (["--tolerance", "nan"], "--tolerance: must be a finite number >= 0"),
    (["--tolerance", "-1"], "--tolerance: must be a finite number >= 0"),
    (["--tolerance", "abc"], "--tolerance: must be a number, got 'abc'"),
    (["--int8", "--calib", ""], "--calib: empty dataset spec"),
    (["--out", "{tmp}/r.onnx"], "--out: {tmp}/r.onnx: its report {tmp}/r.onnx.json is a directory"),
])
def test_export_refuses_bad_options_before_exporting(tiny_model, tmp_path, capsys, monkeypatch, extra, needle):
    monkeypatch.chdir(tmp_path)  # the default --out is under runs/export of the working directory
    (tmp_path / "f").write_text("x")
    (tmp_path / "r.onnx.json").mkdir()
    (tmp_path / "d.onnx").mkdir()
    argv = ["export", "--model", str(tiny_model), "--size", "64"] + [a.format(tmp=tmp_path) for a in extra]
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own refusal
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert needle.format(tmp=tmp_path) in err and "Traceback" not in err
    assert not [f for f in tmp_path.glob("**/*.onnx") if f.is_file()] and not (tmp_path / "runs").exists()


def test_export_checks_its_default_out_too(tiny_model, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("a file where the default folder goes")
    assert cli.main(["export", "--model", str(tiny_model), "--size", "64"]) == 2
    assert "runs exists and is not a directory" in capsys.readouterr().err


def test_weights_with_nan_are_refused_at_load_naming_the_tensor(tiny_model, tmp_path, capsys):
    """NaN scores pass no threshold: a damaged model would report 'no rice, no weed' instead of failing."""
    from agrinav.perception.models import load_model, save_model

    model, meta = load_model(tiny_model)
    name, param = list(model.named_parameters())[-1]
    with torch.no_grad():
        param.fill_(float("nan"))
    bad = tmp_path / "nan.pt"
    save_model(model, bad, meta)
    img = _png(tmp_path / "a.png")
    assert cli.main(["detect", str(img), "--model", str(bad), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert f"nan.pt: weights '{name}' hold NaN or Inf values" in err and "not a model file" not in err


def test_export_check_fails_a_model_with_nan_outputs_and_leaves_no_passing_report(tiny_model, tmp_path, capsys):
    """Finite weights can still give NaN outputs (here a negative BatchNorm variance): the check, whose
    max() used to skip a NaN difference, fails them."""
    from agrinav.perception.models import load_model, save_model

    model, meta = load_model(tiny_model)
    bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    bn.running_var.fill_(-1.0)
    bad = tmp_path / "nan.pt"
    save_model(model, bad, meta)
    out = tmp_path / "o.onnx"
    assert cli.main(["export", "--model", str(tiny_model), "--size", "64", "--out", str(out)]) == 0
    assert (tmp_path / "o.onnx.json").is_file()
    capsys.readouterr()
    assert cli.main(["export", "--model", str(bad), "--size", "64", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "holds NaN or Inf values" in err and "without a report" in err
    assert not (tmp_path / "o.onnx.json").exists()  # the good run's report no longer sits beside the bad file


def test_export_decodes_its_calibration_images_before_exporting(tiny_model, tmp_path, capsys):
    """A truncated image in --calib is named before any file is written (it used to stop the INT8 step
    after the fp32 model was out, with no report); --skip-bad leaves it out."""
    from agrinav.perception.data import generate, write_voc

    write_voc(generate(2, 3, 64), tmp_path / "cal")
    cut = sorted((tmp_path / "cal" / "images").iterdir())[0]
    cut.write_bytes(cut.read_bytes()[:120])
    argv = ["export", "--model", str(tiny_model), "--size", "64", "--int8", "--calib", f"voc:{tmp_path / 'cal'}",
            "--eval-set", "", "--out", str(tmp_path / "m.onnx")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"--calib: {cut}: corrupt or unreadable image" in err and "Traceback" not in err
    assert not list(tmp_path.glob("m*"))
    assert cli.main(argv + ["--skip-bad"]) == 0
    assert (tmp_path / "m_int8.onnx").is_file() and (tmp_path / "m.onnx.json").is_file()


def test_eval_of_a_fixed_size_onnx_graph_at_another_size_is_one_line(tiny_model, tmp_path, capsys):
    import onnxruntime as ort

    p = _onnx_with_meta(tmp_path, tiny_model, "e.onnx", lambda v: v)
    side = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).get_inputs()[0].shape[-1]
    if not isinstance(side, int):
        pytest.skip("this exporter wrote a size-free graph: every size is taken")
    assert cli.main(["eval", "--model", str(p), "--dataset", "synthetic:1:2:64", "--out", str(tmp_path / "ev"),
                     "--size", str(side + 32), "-q"]) == 2
    err = capsys.readouterr().err
    assert f"--size {side + 32}: {p} is an ONNX graph for {side} x {side} px inputs" in err
    assert "onnxruntime failed" not in err  # refused before the data is read, not by the runtime
