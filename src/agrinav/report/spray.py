"""Spraying metrics of a simulated run, scored against the simulator's ground truth (docs/METRICS.md).

A plant's ground footprint is its true image box (from the simulated camera) projected onto the
ground with the camera's calibration and the TRUE pose at that frame, taken from the frame in which the
plant's box centre was closest to the image centre (least perspective stretch). This is the same
footprint definition the detector's boxes get on the way to the boom, and covers the leaves, not
only the hill's base.

Liquid commanded at t lands from t + valve_delay_s until the next command lands: each open nozzle's
patch (``BoomParams`` geometry) is placed with the TRUE pose at t + valve_delay_s and stretched
forward by the true distance driven in one command period; a plant is *sprayed* when its footprint
touches such a patch.

- ``rice_plants_sprayed`` (the safety number, target 0) / ``rice_plants_seen``,
- ``weeds_under_boom``: weeds whose footprint centre passed within the boom's swath (within one patch
  length of the nozzle line, laterally inside the swath, at some command),
  ``weeds_sprayed`` and ``weed_hit_rate`` = sprayed / under boom,
- ``sprayed_fraction``: open nozzle-commands / all nozzle-commands of the run (herbicide relative to
  spraying the whole swath all the time), ``commands``,
- ``weed_outcomes`` (where the series holds the commands' reasons, ``spray.reason``): why each weed
  under the boom was or was not sprayed, counted per outcome. A weed's outcome is ``sprayed`` when it
  was hit; otherwise the furthest step of the boom's decision it reached at the nozzle laterally
  nearest to it, over the commands while its footprint centre was under the boom (the ``under`` test
  above, applied at every command to read the reasons; ``weeds_under_boom`` itself keeps testing every
  second command): ``opened, missed`` (its nozzle opened but the liquid missed it)
  before ``closed: rice veto`` (a weed detection over that nozzle's patch passed the gate and rice
  vetoed it; the detection may be a false one beside the weed: the reason belongs to the nozzle, not
  to the plant) before ``closed: no weed`` (its ground was observed with no weed detection at the
  gate) before ``closed: unobserved``; failing all four, the
  node-level reason it met most often (localization invalid, perception stale, ...), or ``reason
  unknown`` when its commands carried none we know (another publisher's).
- ``log_offset_m_median`` / ``_max``: distance between each patch of the logged spray map
  (``spray_log.geojson``, placed with the fused map pose, as a tractor logs it) and where the liquid
  landed (true pose): the logged map is as good as the map-frame localization.
"""

from __future__ import annotations

import math

import numpy as np

from agrinav.labels import RICE, WEED
from agrinav.nodes.spray import COMMAND_REASONS
from agrinav.spray.discrimination import NO_WEED, SPRAY, UNOBSERVED, VETO

REASON_UNKNOWN = "reason unknown"  # a weed under the boom whose commands carried no reason we know


def plant_footprints(frames, camera, truth_t, truth_x, truth_y, truth_yaw):
    """{plant id: (label, (4, 2) footprint in map)} from the simulated camera's per-frame truth.

    ``frames``: [(t, boxes (N, 4), labels (N,), plant ids (N,))]; ``camera``: CameraParams.
    """
    from agrinav.fusion.camera import GroundCamera
    from agrinav.spray.geometry import transform

    cam = GroundCamera(camera)
    best: dict[int, tuple[float, int, np.ndarray]] = {}
    yaw_u = np.unwrap(truth_yaw)
    for t, boxes, labels, ids in frames:
        if len(ids) == 0:
            continue
        x, y, yaw = (float(np.interp(t, truth_t, v)) for v in (truth_x, truth_y, yaw_u))
        fp = transform(cam.box_footprints(boxes), x, y, yaw)
        c = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2 - cam.cx, (boxes[:, 1] + boxes[:, 3]) / 2 - cam.cy])
        dist = np.hypot(c[:, 0], c[:, 1])
        for k, pid in enumerate(ids.tolist()):
            if pid not in best or dist[k] < best[pid][0]:
                best[pid] = (float(dist[k]), int(labels[k]), fp[k])
    return {pid: (lab, quad) for pid, (_, lab, quad) in best.items()}


def sprayed_patches(series: dict, boom, pose: str = "truth", with_index: bool = False):
    """(M, 4, 2) ground patches (map frame) the open nozzles covered.

    ``pose="truth"``: placed with the TRUE pose (the metrics, see above); ``pose="pose"``: with the
    fused estimate (``/localization/pose``), what a tractor itself knows and logs. ``with_index``: also
    return (landing times (M,), nozzle indices (M,)).
    """
    from agrinav.spray.boom import nozzle_offsets
    from agrinav.spray.geometry import rectangles, transform

    t = series.get("spray.t", np.zeros(0))
    opened = command_array(series, "spray.open", boom).astype(bool)
    ti, ki = np.nonzero(opened)
    if len(ti) == 0:
        empty = np.zeros((0, 4, 2))
        return (empty, np.zeros(0), np.zeros(0, np.int64)) if with_index else empty
    pt = series["pose.t"]
    px, py, pyaw = series[f"{pose}.x"], series[f"{pose}.y"], np.unwrap(series[f"{pose}.yaw"])
    tl = t[ti] + boom.valve_delay_s  # when the liquid lands
    tx, ty, tyaw = (np.interp(tl, pt, v) for v in (px, py, pyaw))
    tx1, ty1 = (np.interp(tl + 1.0 / boom.rate_hz, pt, v) for v in (px, py))
    period_m = np.hypot(tx1 - tx, ty1 - ty)  # driven while one command holds the valve
    y = nozzle_offsets(boom)
    half = boom.footprint_length_m / 2.0
    local = rectangles(boom.x_m - half, boom.x_m + half + period_m, y[ki] - boom.nozzle_spacing_m / 2,
                       y[ki] + boom.nozzle_spacing_m / 2)
    patches = transform(local, tx[:, None], ty[:, None], tyaw[:, None])
    return (patches, tl, ki.astype(np.int64)) if with_index else patches


def spray_log_geojson(series: dict, boom, frame, pose: str = "pose") -> dict:
    """The spray map a tractor logs: one GeoJSON polygon (WGS84 lon/lat) per open nozzle-command.

    Each patch is where the liquid of one command landed, placed with the fused pose estimate
    (``pose="pose"``, as on a real tractor; ``"truth"`` in simulation for comparison) and converted
    from the map frame (ENU about ``frame``'s datum, :class:`agrinav.geo.LocalFrame`) to latitude and
    longitude. Properties: ``t_s`` (landing time), ``nozzle`` (0 = leftmost), ``pose`` (which pose).
    """
    patches, tl, ki = sprayed_patches(series, boom, pose=pose, with_index=True)
    feats = []
    for quad, t, k in zip(patches, tl, ki):
        ring = []
        for e, n in list(quad) + [quad[0]]:
            lat, lon, _alt = frame.to_geodetic(float(e), float(n), 0.0)
            ring.append([round(lon, 9), round(lat, 9)])
        feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                      "properties": {"t_s": round(float(t), 4), "nozzle": int(k), "pose": pose}})
    return {"type": "FeatureCollection", "features": feats,
            "properties": {"datum_lat_deg": frame.lat0_deg, "datum_lon_deg": frame.lon0_deg, "nozzles": boom.nozzle_count,
                           "nozzle_spacing_m": boom.nozzle_spacing_m}}


def command_array(series: dict, key: str, boom, optional: bool = False) -> np.ndarray | None:
    """(commands, nozzles) array of a per-nozzle command series (``spray.open``, ``spray.reason``); a run
    without commands gives a (0, nozzles) array. ``optional`` (``spray.reason``, which another publisher's
    commands may lack): None when the series is absent or not one value per nozzle, where a required one
    raises."""
    n = len(series.get("spray.t", ()))
    v = series.get(key)
    if v is None and optional:
        return None
    if n == 0:
        return np.zeros((0, boom.nozzle_count))
    if v is None:
        raise KeyError(f"series has {n} spray commands (spray.t) but no {key}")
    if not optional:
        return np.asarray(v, float).reshape(n, -1)
    try:
        a = np.asarray(v, float).reshape(n, -1)
    except ValueError:  # ragged, or not a whole number of values per command
        return None
    return a if a.shape[1] == boom.nozzle_count else None


def plant_outcome(met_row: np.ndarray, hit: bool) -> str:
    """One plant's outcome from the commands it met at its nozzle (a row of :func:`boom_passes`' ``met``)
    and whether it was hit; the rules are the module docstring's (``weed_outcomes``)."""
    if hit:
        return "sprayed"
    col = {r: i for i, r in enumerate(COMMAND_REASONS)}
    for r, label in ((SPRAY, "opened, missed"), (VETO, VETO), (NO_WEED, NO_WEED), (UNOBSERVED, UNOBSERVED)):
        if met_row[col[r]] > 0:
            return label
    return COMMAND_REASONS[int(met_row.argmax())] if met_row.any() else REASON_UNKNOWN


def weed_outcomes(met: np.ndarray, hit: np.ndarray) -> dict[str, int]:
    """{outcome: weeds} from ``met`` (weeds x :data:`COMMAND_REASONS`: the commands each weed met at its
    nozzle) and ``hit`` (weeds,), one :func:`plant_outcome` each."""
    out: dict[str, int] = {}
    for row, h in zip(met, hit):
        name = plant_outcome(row, bool(h))
        out[name] = out.get(name, 0) + 1
    return dict(sorted(out.items()))


def boom_passes(series: dict, quads: np.ndarray, boom) -> tuple[np.ndarray, np.ndarray | None]:
    """(under (P,), met (P, len(COMMAND_REASONS)) or None) for plant footprints ``quads`` (P, 4, 2).

    ``under``: the footprint centre passed under the boom - in base_link (TRUE pose) at some command,
    within one patch length of the nozzle line and laterally inside the swath (every second command is
    tested, as the metric always has). ``met``: at every command while it was there, the reason of its
    nozzle (the one laterally nearest to it), counted per reason; None without ``spray.reason``.
    """
    from agrinav.spray.boom import nozzle_offsets

    t = series.get("spray.t", np.zeros(0))
    under = np.zeros(len(quads), bool)
    reason = command_array(series, "spray.reason", boom, optional=True)
    met = None if reason is None else np.zeros((len(quads), len(COMMAND_REASONS)), np.int64)
    if len(t) == 0 or len(quads) == 0:
        return under, met
    yaw_u = np.unwrap(series["truth.yaw"])
    tx, ty, tyaw = (np.interp(t, series["pose.t"], v) for v in (series["truth.x"], series["truth.y"], yaw_u))
    centres = quads.mean(axis=1)
    offsets = nozzle_offsets(boom)
    half_swath = offsets.max() + boom.nozzle_spacing_m / 2
    for k in range(len(t)):
        if met is None and k % 2:
            continue
        dx, dy = centres[:, 0] - tx[k], centres[:, 1] - ty[k]
        c, s = math.cos(tyaw[k]), math.sin(tyaw[k])
        xb, yb = c * dx + s * dy, -s * dx + c * dy
        now = (np.abs(xb - boom.x_m) <= boom.footprint_length_m) & (np.abs(yb) <= half_swath)
        if k % 2 == 0:
            under |= now
        if met is not None and now.any():
            nozzle = np.abs(yb[now, None] - offsets[None, :]).argmin(axis=1)
            code = np.nan_to_num(reason[k], nan=-1.0).astype(np.int64)[nozzle]
            known = (code >= 0) & (code < len(COMMAND_REASONS))
            np.add.at(met, (np.flatnonzero(now)[known], code[known]), 1)
    return under, met


VETO_CAUSES = ("twin", "real_rice", "loose_rice", "other")  # kinds of rice box near a weed
VETO_FLAGS = ("found", "near", *VETO_CAUSES, "true_rice_near")


def veto_cause_flags(pred_boxes: np.ndarray, pred_labels: np.ndarray, pred_scores: np.ndarray, pred_fp: np.ndarray,
                     gt_boxes: np.ndarray, gt_labels: np.ndarray, gt_fp: np.ndarray, margin_m: float = 0.05,
                     gate: float = 0.5) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Which rice boxes lie near each true weed of one frame (an analysis; the boom does not use it).

    Returns (indices of the true weeds in ``gt_*``, {flag: bool per weed}) with the flags
    :data:`VETO_FLAGS`: ``found``, a weed box scoring above ``gate`` (the boom's rule) has IoU >= 0.5
    with it; ``near``, a rice box given (any score) has a ground footprint within ``margin_m`` (the veto's
    margin) of the weed's TRUE footprint; and of those rice boxes, at least one is a ``twin`` (IoU >= 0.5
    with this weed's own box), a ``real_rice`` box (else IoU >= 0.5 with a true rice box), a ``loose_rice``
    box (else IoU 0.1-0.5 with a true rice box) or ``other`` (the rest: false boxes, partial boxes on
    weeds); ``true_rice_near``: a TRUE rice footprint lies within the margin (what the true boxes would
    bring near). Nearness is measured to the weed's footprint, not to the nozzle patch the boom decides
    on, so ``near`` is an upper bound of what can veto the weed.
    """
    from agrinav.perception.evaluate import box_iou
    from agrinav.spray import geometry

    gw, gr = np.flatnonzero(gt_labels == WEED), np.flatnonzero(gt_labels == RICE)
    pw = np.flatnonzero((pred_labels == WEED) & (pred_scores > gate))
    pr = np.flatnonzero(pred_labels == RICE)
    flags = {k: np.zeros(len(gw), bool) for k in VETO_FLAGS}
    if len(gw) == 0:
        return gw, flags
    if len(pw):
        flags["found"] = (box_iou(gt_boxes[gw], pred_boxes[pw]) >= 0.5).any(axis=1)
    if len(gr):
        flags["true_rice_near"] = geometry.overlaps(gt_fp[gw], gt_fp[gr], margin_m).any(axis=1)
    if len(pr) == 0:
        return gw, flags
    near = geometry.overlaps(gt_fp[gw], pred_fp[pr], margin_m)  # (true weeds, rice boxes)
    twin = box_iou(gt_boxes[gw], pred_boxes[pr]) >= 0.5
    on_rice = box_iou(pred_boxes[pr], gt_boxes[gr]).max(axis=1) if len(gr) else np.zeros(len(pr))
    real, loose = (on_rice >= 0.5)[None, :], ((on_rice >= 0.1) & (on_rice < 0.5))[None, :]
    flags["near"] = near.any(axis=1)
    flags["twin"] = (near & twin).any(axis=1)
    flags["real_rice"] = (near & ~twin & real).any(axis=1)
    flags["loose_rice"] = (near & ~twin & loose).any(axis=1)
    flags["other"] = (near & ~twin & ~real & ~loose).any(axis=1)
    return gw, flags


def veto_cause_counts(flags: dict[str, np.ndarray]) -> dict[str, int]:
    """Counts over the *found* weeds of :func:`veto_cause_flags`' flags (a weed counts in each kind of
    rice box near it), plus ``cnn_only``: a rice box near it but no true rice footprint - the weeds a
    detector without those boxes could free."""
    f = np.asarray(flags["found"], bool)
    out = {k: int(np.sum(np.asarray(flags[k], bool) & f)) for k in VETO_FLAGS}
    out["cnn_only"] = int(np.sum(f & flags["near"] & ~flags["true_rice_near"]))
    return out


def veto_causes(*args, **kwargs) -> dict[str, int]:
    """:func:`veto_cause_counts` of one frame's :func:`veto_cause_flags` (same arguments)."""
    return veto_cause_counts(veto_cause_flags(*args, **kwargs)[1])


def outcome_counts(outcomes: dict[str, int]) -> str:
    """``weed_outcomes`` counts, most frequent first: "9 closed: rice veto, 2 sprayed"."""
    return ", ".join(f"{n} {k}" for k, n in sorted(outcomes.items(), key=lambda kv: -kv[1]))


def sprayed_text(sp: dict) -> str:
    """'N of M weeds under the boom sprayed' for a run's summary line, with the weeds hit beside the
    boom's swath (spray reaching a weed whose centre passed outside it) in brackets when there are any."""
    under = sp.get("weeds_under_boom_sprayed", sp["weeds_sprayed"])
    extra = sp["weeds_sprayed"] - under
    return (f"{under} of {sp['weeds_under_boom']} weeds under the boom sprayed"
            + (f" ({extra} more hit beside it)" if extra > 0 else ""))


def outcome_text(spray: dict) -> str:
    """``weed_outcomes`` as one line for a run's summary ("" without them), e.g.
    "weeds under the boom: 9 closed: rice veto, 6 closed: no weed, 2 sprayed"."""
    oc = spray.get("weed_outcomes")
    return "weeds under the boom: " + outcome_counts(oc) if oc else ""


def spray_metrics(series: dict, footprints: dict, boom) -> dict:
    """Truth-scored spraying metrics (see the module docstring); ``boom``: BoomParams."""
    from agrinav.spray.geometry import overlaps

    t = series.get("spray.t", np.zeros(0))
    opened = command_array(series, "spray.open", boom).astype(bool)
    ids = np.array(sorted(footprints), np.int64)
    labels = np.array([footprints[i][0] for i in ids], np.int64)
    quads = np.array([footprints[i][1] for i in ids], np.float64).reshape(-1, 4, 2)
    out = {"commands": int(len(t)), "rice_plants_seen": int((labels == RICE).sum()),
           "weeds_seen": int((labels == WEED).sum())}
    if len(t) == 0:
        return {**out, "rice_plants_sprayed": 0, "weeds_under_boom": 0, "weeds_sprayed": 0,
                "weed_hit_rate": math.nan, "sprayed_fraction": math.nan}
    patches = sprayed_patches(series, boom)
    hit = overlaps(quads, patches).any(axis=1) if len(patches) and len(quads) else np.zeros(len(quads), bool)
    under, met = boom_passes(series, quads, boom)
    weeds = labels == WEED
    if met is not None:
        out["weed_outcomes"] = weed_outcomes(met[under & weeds], hit[under & weeds])
    out.update({
        "rice_plants_sprayed": int((hit & (labels == RICE)).sum()),
        "rice_plant_ids_sprayed": [int(i) for i in ids[hit & (labels == RICE)]],
        "weeds_under_boom": int((under & weeds).sum()),
        "weeds_sprayed": int((hit & weeds).sum()),
        "weeds_under_boom_sprayed": int((hit & weeds & under).sum()),
        "weed_hit_rate": float((hit & weeds & under).sum() / max(1, (under & weeds).sum())),
        "sprayed_fraction": float(opened.mean()),
    })
    if len(patches) and "pose.x" in series:  # the logged spray map (fused pose) against where it landed
        est = sprayed_patches(series, boom, pose="pose")
        off = np.hypot(*(est.mean(axis=1) - patches.mean(axis=1)).T)
        out["log_offset_m_median"] = float(np.median(off))
        out["log_offset_m_max"] = float(off.max())
    return out
