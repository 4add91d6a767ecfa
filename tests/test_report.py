"""Figures and HTML report of an ``agrinav sim`` run, from fake recorder series."""

from __future__ import annotations

import logging
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from agrinav.report.figures import FIGURE_NAMES, FIGURES, drift_at, make_figures
from agrinav.report.html import FIGURE_CAPTIONS, REPORT_FIGURES, flatten_metrics, format_value, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

SCENARIO = {
    "name": "outage_20s",
    "seed": 7,
    "duration_s": 60.0,
    "vehicle": {"speed_mps": 0.33, "max_speed_mps": 1.0},
    "field": {"row_spacing_m": 0.76, "row_count": 6, "row_length_m": 25.0},
    "gnss": {"rate_hz": 1.0, "cep_m": 0.5, "outages": [[15.0, 35.0]], "multipath_jumps": [[45.0, 3.0, -2.0]]},
    "_command": ["agrinav", "sim", "--scenario", "outage_20s", "--out", "runs/x"],
}


def fake_series(duration: float = 60.0, seed: int = 0) -> dict[str, np.ndarray]:
    """A plausible run: 0.33 m/s along +x in a 0.76 m corridor, 20 s outage, one multipath jump."""
    rng = np.random.default_rng(seed)
    s: dict[str, np.ndarray] = {}
    t = np.arange(0.0, duration, 0.05)
    gx = 0.33 * t
    gy = 0.03 * np.sin(0.3 * t)
    in_out = (t >= 15) & (t <= 35)
    drift = np.where(in_out, 0.12 * (t - 15), np.where(t > 35, 2.4 * np.exp(-(t - 35) / 2), 0.0))
    s.update({"pose.t": t, "pose.x": gx + drift, "pose.y": gy + 0.2 * drift, "pose.yaw": np.zeros_like(t),
              "pose.var_x": 0.05 + 0.02 * drift**2, "pose.var_y": 0.05 + 0.02 * drift**2,
              "truth.x": gx, "truth.y": gy, "truth.yaw": np.zeros_like(t)})
    ft = np.arange(0.0, duration, 1.0)
    ft = ft[(ft < 15) | (ft > 35)]
    fxs = 0.33 * ft + rng.normal(0, 0.3, ft.size)
    fys = rng.normal(0, 0.3, ft.size)
    acc = np.ones(ft.size)
    j = ft >= 45
    fxs[j] += 3.0
    fys[j] -= 2.0
    acc[j & (ft < 48)] = 0
    s.update({"fix.t": ft, "fix.x": fxs, "fix.y": fys, "fix.accepted": acc})
    gt = np.arange(0.0, duration, 0.1)
    status = np.where((gt >= 15) & (gt < 17), 1, np.where((gt >= 17) & (gt < 35), 2, 0))
    tsf = np.where((gt >= 15) & (gt < 35), gt - 15, gt % 1.0)
    tsf[0] = np.inf  # no fix yet
    qinf = np.where(status == 2, 1 + 0.5 * tsf, 1.0)
    s.update({"gnss.t": gt, "gnss.status": status, "gnss.time_since_fix": tsf, "gnss.q_inflation": qinf})
    rt = np.arange(0.0, duration, 0.1)
    conf = 0.95 + 0.03 * np.sin(rt)
    lost = ((rt > 50) & (rt < 51)).astype(float)
    conf[lost > 0] = 0.2
    s.update({"rows.t": rt, "rows.left_d": 0.38 - gy[::2][: rt.size], "rows.right_d": -0.38 - gy[::2][: rt.size],
              "rows.confidence": conf, "rows.width": np.full(rt.size, 0.76),
              "rows.left_detected": (rng.random(rt.size) > 0.05).astype(float),
              "rows.right_detected": (rng.random(rt.size) > 0.05).astype(float), "rows.lost": lost})
    valid = 1.0 - lost
    s.update({"cl.t": rt, "cl.lateral_offset": gy[::2][: rt.size] + rng.normal(0, 0.02, rt.size),
              "cl.heading_error": rng.normal(0, 0.02, rt.size), "cl.row_width": 0.76 + rng.normal(0, 0.01, rt.size),
              "cl.valid": valid, "cl.true_cross_track": gy[::2][: rt.size]})
    s.update({"cmd.t": rt, "cmd.v": np.full(rt.size, 0.33), "cmd.w": rng.normal(0, 0.05, rt.size)})
    xs = np.arange(-1.0, 25.0, 0.2)
    ys = (np.arange(6) - 2.5) * 0.76
    px, py = np.meshgrid(xs, ys)
    px, py = px.ravel(), py.ravel()
    kind = np.zeros(px.size)
    wx = rng.uniform(-1, 25, 60)
    wy = rng.uniform(-2.3, 2.3, 60)
    s.update({"field.x": np.r_[px, wx], "field.y": np.r_[py, wy], "field.kind": np.r_[kind, np.ones(60)],
              "field.height": np.r_[rng.uniform(0.3, 0.6, px.size), rng.uniform(0.1, 0.4, 60)]})
    # the spraying path: plant footprints (map) and valve states (10 nozzles at 20 Hz)
    from agrinav.spray.geometry import rectangles

    cx, cy = np.r_[px[:40], wx[:8]], np.r_[py[:40], wy[:8]]
    s["plant.quad"] = rectangles(cx - 0.08, cx + 0.08, cy - 0.08, cy + 0.08)
    s["plant.label"] = np.r_[np.ones(40), np.full(8, 2.0)]
    s["plant.id"] = np.arange(48, dtype=float)
    st = np.arange(0.0, duration, 0.05)
    s["spray.t"] = st
    s["spray.open"] = (rng.random((st.size, 10)) < 0.02).astype(float)
    return s


METRICS = {
    "localization": {"drift_at_outage_end_m": 2.4, "rmse_m": 0.81, "max_error_m": 2.41, "nees_mean": 1.9},
    "rows": {"confidence_min": 0.2, "detection_rate": 0.95},
    "control": {"cross_track_rms_m": 0.021, "cross_track_max_m": 0.031},
    "gnss": {"outage_detected_s": 17.0, "reacquired_s": 35.0},
    "timing": {"real_time_factor": 12.5, "row_detect_ms_median": 0.42, "machine": "2-core CPU dev machine"},
    "weird": {"a<b": 1.0, "list": [1, 2, 3], "nan": float("nan"), "flag": True},
}

SPEC_TABLE = [
    {"metric": "Drift at outage end", "spec": "2.46 m", "measured": "2.40 m", "target": "<= 2.46 m", "pass": True},
    {"metric": "Row confidence min", "spec": "> 0.9", "measured": "0.20", "target": "> 0.9", "pass": False},
    {"metric": "Outage detected <at>", "spec": "~17 s", "measured": "17.0 s", "target": "", "pass": None},
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path]]:
    out = tmp_path_factory.mktemp("run")
    figs = make_figures(fake_series(), SCENARIO, out, strict=True)
    return out, figs


def test_all_figures_written_as_small_pngs(run_dir: tuple[Path, dict[str, Path]]) -> None:
    out, figs = run_dir
    assert list(figs) == list(FIGURE_NAMES)
    for name, path in figs.items():
        assert path.parent == out and path.name == f"{name}.png"
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC
        assert 5_000 < len(data) < 300_000, (name, len(data))


def test_png_size_and_dpi(run_dir: tuple[Path, dict[str, Path]]) -> None:
    from PIL import Image

    for path in run_dir[1].values():
        with Image.open(path) as im:
            w, h = im.size
            assert 600 < w < 1400 and 250 < h < 1600, (path.name, im.size)
            assert round(im.info["dpi"][0]) == 110


def test_missing_keys_skip_that_figure_only(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    s = fake_series(duration=20.0)
    for k in [k for k in s if k.startswith("cmd.")]:
        del s[k]
    del s["rows.confidence"]
    s["field.x"] = np.array([])  # empty counts as missing
    with caplog.at_level(logging.WARNING, logger="agrinav.report.figures"):
        figs = make_figures(s, SCENARIO, tmp_path, strict=True)
    assert set(figs) == {"position", "gnss_status", "centerline", "spray_map"}
    assert not (tmp_path / "controller.png").exists()
    msgs = " ".join(r.getMessage() for r in caplog.records)
    for name in ("controller", "crop_rows", "field_map"):
        assert f"figure {name} skipped" in msgs


def test_optional_series_and_no_scenario(tmp_path: Path) -> None:
    s = fake_series(duration=20.0)
    for k in ("pose.var_x", "pose.var_y", "fix.t", "fix.accepted", "truth.x", "cl.true_cross_track",
              "gnss.q_inflation", "rows.lost", "field.height", "field.kind"):
        del s[k]
    s["cl.valid"] = s["cl.valid"][:-3]  # wrong length: ignored, not fatal
    figs = make_figures(s, None, tmp_path, strict=True)
    assert set(figs) == set(FIGURE_NAMES) - {"spray_map"}  # the spray map is scored with the true pose


def test_empty_series_never_crashes(tmp_path: Path) -> None:
    assert make_figures({}, {}, tmp_path) == {}
    s = {"pose.t": np.arange(5.0), "pose.x": np.arange(4.0), "pose.y": np.arange(5.0)}
    assert make_figures(s, {"gnss": {"outages": [["bad"]]}}, tmp_path) == {}


def test_long_field_without_outage(tmp_path: Path) -> None:
    """Stretched whole-field panel (field 30x longer than wide) and a zoom on the path start."""
    s = fake_series(duration=30.0)
    rng = np.random.default_rng(3)
    s["field.x"] = rng.uniform(0, 300, 3000)
    s["field.y"] = rng.uniform(-4, 4, 3000)
    s["field.kind"] = (rng.random(3000) < 0.1).astype(float)
    s["field.height"] = rng.uniform(0.1, 0.6, 3000)
    figs = make_figures(s, {"name": "long", "gnss": {"outages": []}}, tmp_path, strict=True)
    assert set(figs) == set(FIGURE_NAMES)
    assert figs["field_map"].stat().st_size < 300_000


def test_failing_figure_is_logged_not_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             caplog: pytest.LogCaptureFixture) -> None:
    from agrinav.report import figures as F

    def boom(series: object, scenario: object) -> None:
        raise RuntimeError("kaput")

    monkeypatch.setattr(F, "FIGURES", {"controller": boom, "gnss_status": F.fig_gnss_status})
    with caplog.at_level(logging.WARNING, logger="agrinav.report.figures"):
        figs = make_figures(fake_series(duration=10.0), SCENARIO, tmp_path)
    assert set(figs) == {"gnss_status"}
    assert any("figure controller skipped" in r.getMessage() for r in caplog.records)
    with pytest.raises(RuntimeError):
        make_figures(fake_series(duration=10.0), SCENARIO, tmp_path, strict=True)


def test_drift_at_interpolates() -> None:
    t = np.array([0.0, 1.0, 2.0])
    e = np.array([0.0, 1.0, 3.0])
    assert drift_at(t, e, 1.5) == pytest.approx(2.0)
    assert np.isnan(drift_at(t, e, 5.0))


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.imgs: list[str] = []
        self.external: list[str] = []
        self.rows: list[list[str]] = []
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src") or "")
        for key in ("src", "href"):
            v = a.get(key) or ""
            if re.match(r"^(https?:)?//", v):
                self.external.append(v)
        if tag == "link":
            self.external.append(a.get("href") or "")
        if tag == "tr":
            self._row = []
        if tag in ("td", "th") and self._row is not None:
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._row is not None and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        if tag == "tr" and self._row is not None:
            self.rows.append(self._row)
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def test_report_has_spec_rows_figures_and_metrics(run_dir: tuple[Path, dict[str, Path]]) -> None:
    out, figs = run_dir
    path = write_report(out, METRICS, figs, SCENARIO, SPEC_TABLE)
    assert path == out / "report.html"
    text = path.read_text(encoding="utf-8")
    p = _Collect()
    p.feed(text)
    assert sorted(p.imgs) == sorted(f"{n}.png" for n in FIGURE_NAMES)
    for src in p.imgs:
        assert (out / src).is_file()
    assert p.external == []
    rows = {r[0]: r for r in p.rows if r}
    assert rows["Drift at outage end"][1:4] == ["2.46 m", "2.40 m", "<= 2.46 m"]
    assert "PASS" in rows["Drift at outage end"][4]
    assert "FAIL" in rows["Row confidence min"][4]
    assert "Outage detected <at>" in rows  # parser unescapes: text survived escaping intact
    assert 'class="fail"' in text and 'class="pass"' in text
    assert rows["localization.drift_at_outage_end_m"][1] == "2.4"
    assert rows["timing.real_time_factor"][1] == "12.5"
    assert rows["weird.list"][1] == "[1, 2, 3]"
    assert "2-core CPU dev machine" in text
    assert "agrinav sim --scenario outage_20s --out runs/x" in text
    assert "Measured vs the spec" in text
    assert "15.0-35.0 s (20.0 s)" in text
    assert "t = 45.0 s: dx = +3.00 m, dy = -2.00 m" in text
    assert rows["seed"][1] == "7"
    assert rows["vehicle.speed_mps"][1] == "0.33" and rows["field.row_count"][1] == "6"
    summary = text[text.index('id="scenario"'):text.index('id="spec"')]
    assert "max_speed_mps" not in summary  # not a key parameter; listed under all parameters only
    assert "vehicle.max_speed_mps" in text


def test_report_escapes_html(tmp_path: Path) -> None:
    metrics = {"x<script>alert(1)</script>": {"a<b": "<b>bold</b>"}}
    scen = {"name": "<i>evil</i>", "_command": "agrinav sim --name '<x>'"}
    spec = [{"metric": "m<1>", "spec": "<2", "measured": "&3", "target": ">4", "pass": None}]
    text = write_report(tmp_path, metrics, {}, scen, spec).read_text(encoding="utf-8")
    assert "<script>" not in text and "<i>evil" not in text and "<b>bold" not in text
    assert "x&lt;script&gt;alert(1)&lt;/script&gt;.a&lt;b" in text
    assert "m&lt;1&gt;" in text and "&amp;3" in text
    assert "&lt;i&gt;evil&lt;/i&gt;" in text


def test_report_lists_the_followers_state_changes(tmp_path: Path) -> None:
    """The report's 'Follower state' table: one row per safety.status_changes entry, reasons escaped."""
    ch = [{"t_s": 0.0, "state": "WAITING", "reason": "stop: waiting for rows and localization (<none>)"},
          {"t_s": 1.05, "state": "FOLLOWING", "reason": "following"},
          {"t_s": 21.9, "state": "STOPPED", "reason": "stop: rows lost (no usable row state for 0.60 s > 0.5 s)"}]
    text = write_report(tmp_path, {"safety": {"status_changes": ch}}, {}, {}, []).read_text(encoding="utf-8")
    table = text.split('id="status"')[1].split("</table>")[0]
    assert table.count("<tr><td") == 3 and "<td>STOPPED</td>" in table and "21.9" in table
    assert "(&lt;none&gt;)" in table
    empty = write_report(tmp_path / "e", {}, {}, {}, []).read_text(encoding="utf-8")
    assert "No state changes were recorded" in empty


def test_report_without_figures_notes_missing(tmp_path: Path) -> None:
    text = write_report(tmp_path, {}, {}, {}, []).read_text(encoding="utf-8")
    assert "<img" not in text
    assert "not produced" in text


def test_figure_names_agree() -> None:
    assert tuple(FIGURES) == FIGURE_NAMES == REPORT_FIGURES
    assert set(FIGURE_CAPTIONS) == set(FIGURE_NAMES)


def test_flatten_and_format() -> None:
    flat = flatten_metrics({"a": {"b": 1, "c": {"d": 2.5}}, "e": [1, 2]})
    assert flat == {"a.b": 1, "a.c.d": 2.5, "e": [1, 2]}
    assert format_value(0.123456789) == "0.1235"
    assert format_value(float("nan")) == "n/a"
    assert format_value(None) == "n/a"
    assert format_value(True) == "true"
    assert format_value(12345678.0) == "1.235e+07"
    assert format_value(17.0) == "17.0" and format_value(-3.0) == "-3.0" and format_value(17) == "17"
    assert format_value(np.float32(0.5)) == "0.5" and format_value(np.int64(3)) == "3"
    assert format_value(np.array([1.5, 2.0])) == "[1.5, 2.0]"
    assert format_value(np.bool_(False)) == "false"
    assert format_value(float("inf")) == "inf"


def test_stop_episodes_count_stops_after_the_start_only():
    from agrinav.report.metrics import stop_episodes

    assert stop_episodes(np.array([0.0, 0.0, 0.5, 0.5, 0.0, 0.0, 0.5, 0.0, 0.5])) == 2  # the start-up wait is not one
    assert stop_episodes(np.array([0.0, 0.0, 0.0])) == 0
    assert stop_episodes(np.array([0.5, 0.4, 0.3])) == 0
    assert stop_episodes(np.array([0.5, -0.2, 0.0])) == 1  # reversing is moving
    assert stop_episodes(np.zeros(0)) == 0


def test_bench_nav_markdown_reports_distance_between_stops():
    from agrinav.bench.runner import nav_markdown

    stats = {"control.stop_episodes": {"median": 0.0, "worst": 1.0, "values": [0.0, 1.0]}}
    base = {"seeds": 2, "machine": "m", "wall_s": 1.0}
    two = {**base, "scenarios": {"gap": {"stats": stats, "targets": [],
                                         "stops": {"seeds": 2, "stop_episodes": 2, "distance_m": 36.0}}}}
    assert "2 in 36 m driven over 2 seeds (18 m between stops)" in nav_markdown(two)
    none = {**base, "scenarios": {"spec": {"stats": stats, "targets": [],
                                           "stops": {"seeds": 2, "stop_episodes": 0, "distance_m": 36.0}}}}
    assert "0 in 36 m driven over 2 seeds (no stop)" in nav_markdown(none)


def test_spray_map_marks_why_weeds_under_the_boom_were_not_sprayed() -> None:
    """With the commands' reasons recorded, each unsprayed weed under the boom gets its outcome's marker
    (as spray.weed_outcomes counts it); a sprayed weed and one beside the swath get none; without the
    reasons, no marker."""
    from agrinav.nodes.spray import COMMAND_REASONS
    from agrinav.report.spray import boom_passes, sprayed_patches, weed_outcomes
    from agrinav.spray.boom import BoomParams, nozzle_offsets
    from agrinav.spray.discrimination import NO_WEED, UNOBSERVED, VETO
    from agrinav.spray.geometry import overlaps, rectangles

    s = fake_series(duration=20.0)
    boom = BoomParams()
    y = nozzle_offsets(boom)
    s["spray.open"][:] = 0.0
    codes = np.full(boom.nozzle_count, float(COMMAND_REASONS.index(VETO)))
    codes[-1] = COMMAND_REASONS.index(NO_WEED)  # the rightmost nozzle saw no weed
    codes[-2] = COMMAND_REASONS.index(UNOBSERVED)  # the one beside it was blind
    s["spray.reason"] = np.tile(codes, (len(s["spray.t"]), 1))
    k = len(s["pose.t"]) // 2  # weeds on the true path, where the boom's nozzle line passes mid-run
    x, yy, yaw = s["truth.x"][k], s["truth.y"][k], s["truth.yaw"][k]
    along, across = np.array([0.0, 0.3, 0.6, 0.9, 0.0]), np.array([y[0], y[0], y[-1], y[-2], 2.0])
    wx = x + (boom.x_m + along) * np.cos(yaw) - across * np.sin(yaw)
    wy = yy + (boom.x_m + along) * np.sin(yaw) + across * np.cos(yaw)
    weeds = np.flatnonzero(s["plant.label"] == 2)[:5]  # 0, 1 vetoed (left), 2 no weed, 3 unobserved, 4 beside
    s["plant.quad"][weeds] = rectangles(wx - 0.03, wx + 0.03, wy - 0.03, wy + 0.03)
    t1 = s["spray.t"][np.argmin(np.abs(s["spray.t"] - s["pose.t"][k]))]  # spray weed 1: open nozzle 0 there
    s["spray.open"][np.abs(s["spray.t"] - (t1 + 0.3 / 0.33)) < 0.2, 0] = 1.0

    def labels(series):
        fig = FIGURES["spray_map"](series, SCENARIO)
        return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]

    quads, weed = s["plant.quad"], s["plant.label"] == 2
    under, met = boom_passes(s, quads, boom)
    hit = overlaps(quads, sprayed_patches(s, boom)).any(axis=1)
    assert under[weeds].tolist() == [True, True, True, True, False] and hit[weeds].tolist()[:2] == [False, True]
    oc = weed_outcomes(met[under & weed], hit[under & weed])
    got = labels(s)
    assert oc.get("sprayed", 0) >= 1 and oc[VETO] >= 1 and oc[NO_WEED] >= 1 and oc[UNOBSERVED] >= 1
    assert f"weed closed by the rice veto ({oc[VETO]})" in got
    assert f"no weed detected over it ({oc[NO_WEED]})" in got
    others = sum(n for name, n in oc.items() if name not in ("sprayed", VETO, NO_WEED))
    assert f"not sprayed, other reason (weed_outcomes) ({others})" in got
    del s["spray.reason"]
    assert not any("rice veto" in t or "other reason" in t for t in labels(s))


def test_a_run_without_the_spraying_path_skips_its_spray_map_without_a_warning(tmp_path: Path,
                                                                              caplog: pytest.LogCaptureFixture) -> None:
    s = {k: v for k, v in fake_series(duration=20.0).items() if not k.startswith(("spray.", "plants."))}
    for enabled, warned in ((False, False), (True, True)):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="agrinav.report.figures"):
            figs = make_figures(s, {**SCENARIO, "detection": {"enabled": enabled}}, tmp_path, strict=True)
        assert "spray_map" not in figs
        rec = [r for r in caplog.records if "figure spray_map skipped" in r.getMessage()]
        assert len(rec) == 1 and (rec[0].levelno == logging.WARNING) == warned


def test_the_spray_map_draws_without_matplotlib_overriding_its_limits(tmp_path: Path,
                                                                       caplog: pytest.LogCaptureFixture) -> None:
    """Both limits fixed at an equal aspect made matplotlib override them, with two warnings in every
    main-job run; the map now sets data limits and lets the aspect take the view."""
    with caplog.at_level(logging.WARNING, logger="matplotlib"):
        figs = make_figures(fake_series(duration=20.0), SCENARIO, tmp_path, strict=True)
    assert "spray_map" in figs
    assert not [r for r in caplog.records if "Ignoring fixed" in r.getMessage()]


def test_stop_reasons_read_as_commands_not_stops():
    from agrinav.report.metrics import stop_reasons_text

    assert stop_reasons_text({"stop: waiting for rows and localization": 1, "stop: rows lost": 333}) == (
        "zero /cmd_vel commands by reason: waiting for rows and localization 1, rows lost 333")
    assert stop_reasons_text({}) == "zero /cmd_vel commands by reason: none"
