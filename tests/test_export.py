"""ONNX export round trip against PyTorch, the failing check, INT8, the export command."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from agrinav.perception import cli  # noqa: E402
from agrinav.perception.export import ExportError, anchors_path, check_onnx, export_onnx, quantize_int8  # noqa: E402

SIZE = 96
OPTS = dict(channels=[8, 8, 16, 16, 32], convs_per_stage=1, separable=False, fpn_channels=16, head_channels=16,
            head_convs=1, head_norm="bn")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from agrinav.perception.models import build_model, save_model

    torch.manual_seed(1)
    m = build_model("lightweight_ds", input_size=SIZE, **OPTS).eval()
    # non-trivial BatchNorm statistics, as after training
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 1.5)
    d = tmp_path_factory.mktemp("exp")
    p = d / "tiny.pt"
    save_model(m, p, {"input_size": SIZE})
    onnx_path = d / "tiny.onnx"
    meta = export_onnx(m, onnx_path, SIZE, {"input_size": SIZE})
    return m, p, onnx_path, meta


def test_onnx_outputs_match_pytorch(tiny):
    m, _, path, meta = tiny
    proto = onnx.load(str(path))
    assert proto.opset_import[0].version == 17
    assert meta["outputs"] == ["cls_logits", "bbox_regression"]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((2, 3, SIZE, SIZE)).astype(np.float32)  # batch 2: dynamic axis
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"images": x})))
    with torch.no_grad():
        ref = m(torch.from_numpy(x))
    for k in ("cls_logits", "bbox_regression"):
        assert got[k].shape == tuple(ref[k].shape)
        assert np.max(np.abs(got[k] - ref[k].numpy())) < 1e-4
    assert np.allclose(np.load(anchors_path(path)), ref["anchors"].numpy())
    rep = check_onnx(m, path, SIZE, tolerance=1e-3)
    assert rep["max_abs_diff"] < 1e-4 and rep["inputs"] >= 2


def test_onnx_detector_gives_the_pytorch_detections(tiny):
    from agrinav.perception.detect import load_detector, load_onnx_detector

    _, p, path, _ = tiny
    img = np.random.default_rng(2).integers(0, 255, (80, 120, 3), dtype=np.uint8)
    a = load_detector(p).predict(img, score_threshold=0.001)
    b = load_onnx_detector(path).predict(img, score_threshold=0.001)
    assert len(a["labels"]) == len(b["labels"]) > 0
    assert np.array_equal(a["labels"], b["labels"])
    assert np.allclose(a["boxes"], b["boxes"], atol=1e-2) and np.allclose(a["scores"], b["scores"], atol=1e-4)


def test_check_fails_loudly_when_outputs_disagree(tiny, tmp_path):
    from agrinav.perception.models import build_model

    m, _, path, _ = tiny
    other = build_model("lightweight_ds", input_size=SIZE, **OPTS).eval()
    other.load_state_dict(m.state_dict())
    with torch.no_grad():
        next(other.head.parameters()).add_(0.5)
    with pytest.raises(ExportError, match="differs from PyTorch"):
        check_onnx(other, path, SIZE, tolerance=1e-3)


@pytest.mark.parametrize("mode", ["dynamic", "static"])
def test_int8_quantisation_runs_and_keeps_the_interface(tiny, tmp_path, mode):
    _, _, path, _ = tiny
    q = tmp_path / f"q_{mode}.onnx"
    rep = quantize_int8(path, q, SIZE, mode=mode, calib="synthetic:3:4:96")
    assert q.is_file() and rep["mode"] == mode
    proto = onnx.load(str(q))
    assert {p.key for p in proto.metadata_props} >= {"agrinav"}
    ops = {n.op_type for n in proto.graph.node}
    assert ops & {"QuantizeLinear", "DequantizeLinear", "ConvInteger", "DynamicQuantizeLinear", "QLinearConv"}
    sess = ort.InferenceSession(str(q), providers=["CPUExecutionProvider"])
    out = sess.run(None, {"images": np.zeros((1, 3, SIZE, SIZE), np.float32)})
    assert out[0].shape[-1] == 2 and out[1].shape[-1] == 4


def test_export_command_writes_model_and_report(tiny, tmp_path, capsys):
    _, p, _, _ = tiny
    out = tmp_path / "cmd.onnx"
    rc = cli.main(["export", "--model", str(p), "--format", "onnx", "--out", str(out), "--int8",
                   "--int8-mode", "dynamic", "--eval-set", "synthetic:4:2:96", "--threads", "1"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads((tmp_path / "cmd.onnx.json").read_text())
    assert rep["check"]["max_abs_diff"] < 1e-3 and rep["opset"] == 17 and rep["fps_fp32"]["fps"] > 0
    assert "AP50_loss" in rep["int8"]["accuracy"] and (tmp_path / "cmd_int8.onnx").is_file()
    assert "max |onnxruntime - torch|" in capsys.readouterr().out


def test_export_bad_model_is_a_one_line_error(tmp_path, capsys):
    rc = cli.main(["export", "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path / "x.onnx")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "none.pt" in err[0]


def test_exporting_an_onnx_file_is_refused_and_leaves_it_untouched(tiny, tmp_path, capsys):
    """An .onnx holds no PyTorch weights: exporting its decode-only twin would write an untrained model
    that passes its own check. The command refuses, naming the file, and does not overwrite it."""
    from agrinav.perception import bench
    from agrinav.perception.detect import DetectError

    _, _, path, _ = tiny
    before = path.read_bytes()
    rc = cli.main(["export", "--model", str(path), "--out", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and str(path) in err[0] and "PyTorch weights" in err[0]
    assert path.read_bytes() == before
    with pytest.raises(DetectError, match="the benchmark"):
        bench.bench_detection(str(tmp_path / "b"), str(path), "synthetic:0:2:96", latency=False)


def test_end_to_end_speed_is_timed_at_the_spraying_paths_settings():
    """The benchmark's end-to-end FPS calls the detector as the detection node does (its rice and weed
    thresholds, candidate and detection limits), on the frame it is given."""
    from agrinav.nodes.weed_detection import WeedDetectionParams
    from agrinav.perception.bench import e2e_fps

    calls, shapes = [], []

    class Fake:
        def batch_predictor(self, thr, max_detections, candidate_limit=None):
            calls.append((thr, max_detections, candidate_limit))

            def run(images):
                shapes.append(tuple(images.shape))
                return [{"labels": np.array([1, 2, 2])}]
            return run

    frame = np.full((300, 400, 3), 120, np.uint8)
    r = e2e_fps(Fake(), size=64, runs=2, warmup=1, image_hw=(128, 128), frame=frame)
    p = WeedDetectionParams()
    assert calls == [({1: p.rice_threshold, 2: p.weed_threshold}, p.max_detections, p.max_candidates)]
    assert shapes == [(1, 3, 64, 64)] * 3 and r["boxes_out"] == 3 and r["fps"] > 0
    assert r["thresholds"] == {"rice": p.rice_threshold, "weed": p.weed_threshold}


def test_detection_benchmark_writes_its_tables(tiny, tmp_path, monkeypatch):
    """The detection benchmark end to end on a tiny model and set: the JSON holds the ranking bound and
    the per-box outcomes of each test set, and the Markdown page draws them."""
    from agrinav.perception import bench

    monkeypatch.delenv("AGRINAV_DATA_DIR", raising=False)
    _, path, _, _ = tiny
    res = bench.bench_detection(str(tmp_path), str(path), "synthetic:0:4:96", fps_size=64, fps_runs=2, int8=False,
                                latency=False, cwfid=False)
    for key in ("synthetic", "synthetic_difficult_ignored"):
        assert set(res[key]["ranking_bound"]["recall_ceiling"]) == {"rice", "weed"}
        assert {"rice", "weed"} <= set(res[key]["errors"])
    assert "difficult (any class)" not in res["synthetic"]["errors"]  # every box counts there
    md = (tmp_path / "BENCH_DETECTION.md").read_text()
    assert "| oracle re-ranking: AP50 |" in md and "What became of each box at the deployment thresholds" in md
    # the untrained model scores under the deployment thresholds: give its table a row to draw
    from agrinav.perception.evaluate import DETECTION_KINDS

    res["synthetic"]["detections"] = {"weed": {"detections": 7, **{k: 1 / 7 for k in DETECTION_KINDS}}}
    md = bench.markdown(res)
    assert "What each detection at those scores is" in md
    assert "`synthetic:0:4:96`, every box: weed | 7 | " + " | ".join(["0.143"] * 7) + " |" in md
    assert f"`synthetic:0:4:96`, every box: rice | {res['synthetic']['errors']['rice']['boxes']} |" in md
    assert json.loads((tmp_path / "bench_detection.json").read_text())["cwfid_test"]["not_measured"]
