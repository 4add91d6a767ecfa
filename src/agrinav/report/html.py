"""Self-contained ``report.html`` of one ``agrinav sim`` run.

The page has inline CSS and no external resources; figures are referenced by paths relative to the
report's folder, so the whole ``--out`` directory can be moved or zipped. Every piece of text that
comes from metrics, scenario or the spec table is passed through :func:`html.escape`.

Sections: title and verdict, scenario summary (name, seed, duration, outages, multipath jumps),
"Measured vs the spec" (rows ``{"metric", "spec", "measured", "target", "pass"}`` with pass/fail
colouring; ``pass`` None means "not judged"), the figures with captions, the full metrics table
(flattened dotted keys), provenance (agrinav version, command line from ``scenario["_command"]``,
machine from ``metrics["timing"]["machine"]``) and all scenario parameters.
"""

from __future__ import annotations

import datetime as _dt
import html
import logging
import math
import numbers
import os
import platform
import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

logger = logging.getLogger("agrinav.report.html")

#: Figure names in report order (same as agrinav.report.figures.FIGURE_NAMES; kept here so the
#: report does not import matplotlib).
REPORT_FIGURES: tuple[str, ...] = ("position", "gnss_status", "crop_rows", "centerline", "controller", "field_map",
                                   "spray_map")

FIGURE_CAPTIONS: dict[str, str] = {
    "position": (
        "EKF-fused localization against simulator ground truth. Top and middle: x (east) and y (north) "
        "with the EKF's +-2 sigma band and the GNSS fixes (rejected fixes marked x); programmed GNSS "
        "outages shaded red. Bottom: Euclidean position error, with the drift at outage end annotated "
        "(spec: 2.46 m after a 20 s outage)."
    ),
    "gnss_status": (
        "GNSS signal status over time (AVAILABLE / DEGRADED / OUTAGE), time since the last valid fix and the "
        "process-noise inflation Q_DR = Q_base (1 + 0.5 t_DR). Dashed lines mark when OUTAGE was declared and "
        "when the fix was re-acquired."
    ),
    "crop_rows": (
        "EKF-filtered crop row detection. Top: signed left (> 0) and right (< 0) row distances; ticks mark scans "
        "where a row was not detected and the row EKF ran prediction-only. Bottom: confidence with the spec's "
        "0.9 reference; grey spans are where the rows were lost."
    ),
    "centerline": (
        "Row centreline tracking: lateral offset with the +-0.3 m spec band and the true cross-track error "
        "(top), heading error (middle) and measured row width (bottom)."
    ),
    "controller": (
        "Pure pursuit controller output: linear velocity with the 0.33 m/s nominal reference (top) and angular "
        "velocity (bottom)."
    ),
    "field_map": (
        "Top-down field map (map frame, x east, y north): rice plants (green) and weeds (brown), marker size by "
        "plant height, true path (black), EKF estimate (dashed blue), GNSS fixes and the path segment during the "
        "GNSS outage (red). Top: whole field; bottom: zoom on the dashed box."
    ),
    "spray_map": (
        "The spraying path against ground truth: every plant the camera saw, as its true box projected onto the "
        "ground (rice green, weeds brown; filled = touched by spray; magenta = rice sprayed, which must never "
        "happen), and the ground the open nozzles covered (blue), placed with the true pose. Weeds that passed under "
        "the boom unsprayed are marked by why (spray.weed_outcomes): red x = a weed detection over its nozzle passed the "
        "gate and the rice veto closed it, grey circle = no weed detected over it, grey triangle = another "
        "reason (opened but missed, unobserved, ...)."
    ),
}

#: Scenario parameters shown in the summary when present (flattened keys of the Scenario dataclass).
KEY_PARAMETERS: tuple[str, ...] = (
    "vehicle.speed_mps", "vehicle.wheel_slip", "vehicle.slip_start_s",
    "field.row_spacing_m", "field.row_count", "field.row_length_m", "field.row_curvature_radius_m",
    "field.gap_length_m", "field.gap_start_m",
    "imu.orientation_noise_rad", "imu.yaw_bias_rad", "imu.gyro_bias_initial_rps",
    "odom.velocity_noise_mps", "gnss.rate_hz", "gnss.cep_m", "gnss.degraded", "lidar.rate_hz",
)

_CSS = """
body { font-family: -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; color: #222;
       max-width: 1100px; margin: 1.5em auto; padding: 0 1em; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ccc; padding-bottom: 0.15em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.92em; }
th, td { border: 1px solid #d0d0d0; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
td.num { font-family: ui-monospace, Menlo, Consolas, monospace; text-align: right; }
tr.pass td { background: #e8f6e8; } tr.fail td { background: #fbe4e4; } tr.na td { background: #f6f6f6; }
span.pass { color: #1a7f1a; font-weight: bold; } span.fail { color: #b31b1b; font-weight: bold; }
span.na { color: #777; }
.verdict { font-size: 1.05em; margin: 0.3em 0 1em 0; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; height: auto; border: 1px solid #e0e0e0; }
figcaption { font-size: 0.9em; color: #444; margin-top: 0.3em; }
.missing { color: #996; font-style: italic; }
code, pre { font-family: ui-monospace, Menlo, Consolas, monospace; font-size: 0.9em; }
pre { background: #f6f6f6; padding: 0.5em; overflow-x: auto; white-space: pre-wrap; }
nav a { margin-right: 0.8em; }
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def flatten_metrics(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"a.b.c": leaf}``; lists and other non-mapping values are leaves."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            sub = flatten_metrics(v, key)
            if sub:
                out.update(sub)
            else:
                out[key] = v
        else:
            out[key] = v
    return out


def format_value(v: Any) -> str:
    """Plain-text rendering of a metric leaf: 4 significant digits for reals, "n/a" for None/NaN.

    Integers stay exact; sequences and mappings are rendered element-wise.
    """
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "true" if v else "false"
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()  # numpy arrays and scalars
        if isinstance(v, bool):
            return "true" if v else "false"
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        f = float(v)
        if math.isnan(f):
            return "n/a"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        txt = f"{f:.4g}"
        # Keep a float looking like a float: 17.0 -> "17.0", not "17".
        return txt + ".0" if txt.lstrip("-").isdigit() else txt
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k}: {format_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    return str(v)


def _seconds(v: Any) -> str:
    try:
        return f"{float(v):.1f}"
    except (TypeError, ValueError):
        return format_value(v)


def _scenario_summary(scenario: Mapping[str, Any]) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    for key, label in (("name", "scenario"), ("description", "description"), ("seed", "seed"),
                       ("duration_s", "duration [s]")):
        if key in scenario:
            rows.append((label, format_value(scenario[key])))
    gnss = scenario.get("gnss") if isinstance(scenario.get("gnss"), Mapping) else {}
    outages = gnss.get("outages") or []
    try:
        txt = ", ".join(f"{_seconds(a)}-{_seconds(b)} s ({float(b) - float(a):.1f} s)" for a, b in outages)
    except (TypeError, ValueError):
        txt = format_value(outages)
    rows.append(("GNSS outages", txt or "none"))
    jumps = gnss.get("multipath_jumps") or []
    try:
        jtxt = ", ".join(f"t = {_seconds(j[0])} s: dx = {float(j[1]):+.2f} m, dy = {float(j[2]):+.2f} m"
                         for j in jumps)
    except (TypeError, ValueError, IndexError):
        jtxt = format_value(jumps)
    rows.append(("multipath jumps", jtxt or "none"))
    # Key parameters: the spec experiment's (Experimental Setup) where the scenario has them, else
    # the scalar leaves one level down (the full list is in "All scenario parameters").
    flat = flatten_metrics({k: v for k, v in scenario.items() if not str(k).startswith("_")})
    keys = [k for k in KEY_PARAMETERS if k in flat]
    if not keys:
        keys = [k for k, v in flat.items() if k.count(".") == 1 and not k.startswith("gnss.outages")
                and not k.startswith("gnss.multipath_jumps")
                and (isinstance(v, (numbers.Real, str, bool)) or v is None)][:20]
    rows.extend((k, format_value(flat[k])) for k in keys)
    return rows


def _kv_table(rows: Sequence[tuple[str, str]], head: tuple[str, str] = ("parameter", "value")) -> str:
    body = "\n".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<table>\n<tr><th>{_e(head[0])}</th><th>{_e(head[1])}</th></tr>\n{body}\n</table>"


def _spec_section(spec_table: Sequence[Mapping[str, Any]]) -> tuple[str, str]:
    """(verdict line, table html)."""
    if not spec_table:
        return "", '<p class="missing">No spec rows were given.</p>'
    n_pass = n_fail = 0
    lines = ["<table>", "<tr><th>metric</th><th>spec</th><th>measured</th><th>target</th><th>result</th></tr>"]
    for row in spec_table:
        ok = row.get("pass")
        if ok is True:
            cls, word = "pass", "PASS"
            n_pass += 1
        elif ok is False:
            cls, word = "fail", "FAIL"
            n_fail += 1
        else:
            cls, word = "na", "not judged"
        cells = "".join(f"<td>{_e(row.get(k, ''))}</td>" for k in ("metric", "spec", "measured", "target"))
        lines.append(f'<tr class="{cls}">{cells}<td><span class="{cls}">{word}</span></td></tr>')
    lines.append("</table>")
    n_na = len(spec_table) - n_pass - n_fail
    cls = "fail" if n_fail else "pass"
    verdict = (f'<p class="verdict"><span class="{cls}">{n_pass} of {n_pass + n_fail} judged spec rows pass'
               f'</span>{f", {n_na} not judged" if n_na else ""}.</p>')
    return verdict, "\n".join(lines)


def _img_src(path: Path, out_dir: Path) -> str:
    try:
        rel = os.path.relpath(Path(path).resolve(), out_dir.resolve())
    except ValueError:  # other drive (Windows)
        return Path(path).resolve().as_uri()
    return quote(Path(rel).as_posix())


def _figures_section(figures: Mapping[str, Path], out_dir: Path) -> str:
    parts = []
    names = [n for n in REPORT_FIGURES if n in figures] + [n for n in figures if n not in REPORT_FIGURES]
    for i, name in enumerate(names, 1):
        src = _img_src(Path(figures[name]), out_dir)
        cap = FIGURE_CAPTIONS.get(name, f"Figure {name}.")
        parts.append(f'<figure id="fig-{_e(name)}"><img src="{_e(src)}" alt="{_e(name)} figure">'
                     f"<figcaption><b>Figure {i} ({_e(name)}).</b> {_e(cap)}</figcaption></figure>")
    missing = [n for n in REPORT_FIGURES if n not in figures]
    if missing:
        parts.append(f'<p class="missing">Figures not produced (their series were missing from the run): '
                     f'{_e(", ".join(missing))}.</p>')
    return "\n".join(parts)


def _status_section(metrics: Mapping[str, Any]) -> str:
    """The row follower's state changes (``safety.status_changes``) as a table: when it waited, followed
    and stopped, and why."""
    changes = (metrics.get("safety") or {}).get("status_changes") if isinstance(metrics.get("safety"), Mapping) else None
    if not changes:
        return '<p class="missing">No state changes were recorded.</p>'
    rows = [f'<tr><td class="num">{_e(_seconds(c.get("t_s")))}</td><td>{_e(c.get("state", ""))}</td>'
            f'<td>{_e(c.get("reason", ""))}</td></tr>' for c in changes if isinstance(c, Mapping)]
    return ("<table>\n<tr><th>t (s)</th><th>state</th><th>reason</th></tr>\n" + "\n".join(rows) + "\n</table>")


def _metrics_table(metrics: Mapping[str, Any]) -> str:
    flat = flatten_metrics(metrics)
    if not flat:
        return '<p class="missing">No metrics were recorded.</p>'
    rows = []
    for k, v in flat.items():
        num = isinstance(v, numbers.Real) and not isinstance(v, bool)
        td = '<td class="num">' if num else "<td>"
        rows.append(f"<tr><td>{_e(k)}</td>{td}{_e(format_value(v))}</td></tr>")
    return "<table>\n<tr><th>metric</th><th>value</th></tr>\n" + "\n".join(rows) + "\n</table>"


def _provenance(metrics: Mapping[str, Any], scenario: Mapping[str, Any]) -> list[tuple[str, str]]:
    try:
        from agrinav import __version__ as version
    except ImportError:  # pragma: no cover
        version = "unknown"
    rows = [("agrinav version", str(version))]
    cmd = scenario.get("_command")
    if cmd:
        if isinstance(cmd, (list, tuple)):
            cmd = shlex.join(str(c) for c in cmd)
        rows.append(("command line", str(cmd)))
    timing = metrics.get("timing") if isinstance(metrics.get("timing"), Mapping) else {}
    if "machine" in timing:
        rows.append(("machine", format_value(timing["machine"])))
    for k, v in scenario.items():
        if str(k).startswith("_") and k != "_command":
            rows.append((str(k).lstrip("_"), format_value(v)))
    rows.append(("python", platform.python_version()))
    for mod in ("numpy", "matplotlib"):
        try:
            rows.append((mod, __import__(mod).__version__))
        except ImportError:  # pragma: no cover
            pass
    rows.append(("report written (UTC)", _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")))
    return rows


def write_report(out_dir: str | Path, metrics: Mapping[str, Any] | None, figures: Mapping[str, Path] | None,
                 scenario: Mapping[str, Any] | None, spec_table: Sequence[Mapping[str, Any]] | None,
                 *, title: str | None = None) -> Path:
    """Write ``out_dir/report.html`` and return its path.

    ``figures`` maps figure names (see :data:`REPORT_FIGURES`) to PNG paths, typically the result of
    :func:`agrinav.report.figures.make_figures`; images are linked relative to ``out_dir``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = metrics if isinstance(metrics, Mapping) else {}
    scenario = scenario if isinstance(scenario, Mapping) else {}
    figures = figures or {}
    spec_table = list(spec_table or [])
    name = scenario.get("name")
    title = title or (f"AgriNav simulation report: {name}" if name else "AgriNav simulation report")

    verdict, spec_html = _spec_section(spec_table)
    params = flatten_metrics({k: v for k, v in scenario.items() if not str(k).startswith("_")})
    doc = f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title>
<style>{_CSS}</style>
</head>
<body>
<h1>{_e(title)}</h1>
{verdict}
<nav><a href="#scenario">Scenario</a><a href="#spec">Measured vs the spec</a><a href="#figures">Figures</a>
<a href="#status">Follower state</a><a href="#metrics">All metrics</a><a href="#provenance">Provenance</a></nav>
<h2 id="scenario">Scenario</h2>
{_kv_table(_scenario_summary(scenario))}
<h2 id="spec">Measured vs the spec</h2>
{spec_html}
<h2 id="figures">Figures</h2>
{_figures_section(figures, out)}
<h2 id="status">Follower state (/navigation/status changes)</h2>
{_status_section(metrics)}
<h2 id="metrics">All metrics</h2>
{_metrics_table(metrics)}
<h2 id="provenance">Provenance</h2>
{_kv_table(_provenance(metrics, scenario), ("item", "value"))}
<details><summary>All scenario parameters</summary>
{_kv_table([(k, format_value(v)) for k, v in params.items()]) if params else '<p class="missing">none</p>'}
</details>
</body>
</html>
"""
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    logger.info("report written to %s", path)
    return path
