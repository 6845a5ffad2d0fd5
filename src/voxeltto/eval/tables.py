"""Result tables: per-scene and aggregate rows, written as JSON, CSV and paper-style Markdown.

A *row* is one (method, setting, protocol) with one column per metric; scenes are averaged with
equal weight (a metric missing in a scene, e.g. depth on a dataset without depth, is averaged
over the scenes that have it, and the row says how many in ``scenes``). Markdown tables follow
the papers' layout: methods/settings as rows, PSNR / SSIM / LPIPS / depth metrics as columns,
one table per protocol, with the depth scale policy and LPIPS availability stated under them.
Numbers are rounded only in Markdown (:data:`MD_DECIMALS`); JSON and CSV hold full precision.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from voxeltto.core.errors import InputError
from voxeltto.io.atomic import atomic_write_text

__all__ = [
    "METRICS",
    "SURFACE_METRICS",
    "MD_DECIMALS",
    "Metric",
    "scene_rows",
    "aggregate_rows",
    "rows_to_csv",
    "markdown_tables",
    "write_json",
    "write_csv",
    "format_value",
    "to_jsonable",
    "load_aggregate",
    "merge_runs",
]


@dataclass(frozen=True)
class Metric:
    key: str
    header: str
    higher_is_better: bool
    decimals: int


METRICS: tuple[Metric, ...] = (
    Metric("psnr", "PSNR", True, 2),
    Metric("ssim", "SSIM", True, 4),
    Metric("lpips", "LPIPS", False, 4),
    Metric("rmse", "RMSE", False, 3),
    Metric("abs_rel", "AbsRel", False, 4),
    Metric("delta_1.05", "δ<1.05", True, 4),
    Metric("delta_1.10", "δ<1.10", True, 4),
    Metric("delta_1.25", "δ<1.25", True, 4),
    Metric("coverage", "cover", True, 4),
)
# DTU Chamfer of the fused rendered depth (mm); columns only where a row carries them (dtu)
SURFACE_METRICS: tuple[Metric, ...] = (
    Metric("chamfer_acc", "Acc. (mm)", False, 3),
    Metric("chamfer_comp", "Comp. (mm)", False, 3),
    Metric("chamfer_overall", "Overall (mm)", False, 3),
)
MD_DECIMALS = {m.key: m.decimals for m in METRICS + SURFACE_METRICS}
POSE_METRICS = ("rot_err_deg_mean", "rot_err_deg_max", "trans_err_mean", "trans_err_max")
PROTOCOL_TITLES = {"input": "Input views (context re-rendered)", "test": "Test views (novel-view synthesis)"}


def to_jsonable(x: Any) -> Any:
    """Floats NaN/inf -> None (JSON has neither); tensors and numpy scalars -> Python."""
    if hasattr(x, "tolist") and not isinstance(x, list | tuple | dict | str):
        x = x.tolist()
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    return x


def write_json(path: str | Path, data: Any) -> Path:
    path = Path(path)
    atomic_write_text(path, json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")
    return path


# the keys every aggregate row carries (what the tables print beside the metrics)
AGGREGATE_KEYS = ("method", "setting", "protocol", "scenes", "views")


def load_aggregate(path: str | Path) -> list[dict]:
    """The rows of an ``aggregate.json`` written by :func:`voxeltto.eval.runner.run_eval`."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: unreadable aggregate.json ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise InputError(f"{path}: not an aggregate.json (no 'rows' list)")
    for i, row in enumerate(data["rows"]):
        missing = [k for k in AGGREGATE_KEYS if not isinstance(row, dict) or k not in row]
        if missing:
            raise InputError(f"{path}: row {i} has no {', '.join(map(repr, missing))}: not an aggregate.json "
                             "written by voxeltto eval, or a damaged one")
    return data["rows"]


def scene_rows(scene_result: dict, method: str) -> list[dict]:
    """Flat rows (one per setting x protocol) of one scene's result (``scenes/<scene>.json`` of
    :func:`voxeltto.eval.runner.run_eval`)."""
    rows = []
    for st in scene_result["settings"]:
        pose = st.get("pose") or {}
        for proto in ("input", "test"):
            m = st.get(proto)
            if m is None:
                continue
            row = {
                "scene": scene_result["scene"],
                "method": method,
                "setting": st["setting"],
                "protocol": proto,
                "views": m["views"],
                "depth_scale": st["depth_scale"],
            }
            for met in METRICS:
                row[met.key] = m.get(met.key)
            for met in SURFACE_METRICS:
                if met.key in m:
                    row[met.key] = m[met.key]
            if pose:
                row["pose_align"] = pose.get("align")
                row["rot_err_deg_mean"] = pose["rot_err_deg"]["mean"]
                row["rot_err_deg_max"] = pose["rot_err_deg"]["max"]
                row["trans_err_mean"] = pose["trans_err"]["mean"]
                row["trans_err_max"] = pose["trans_err"]["max"]
            rows.append(row)
    return rows


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def aggregate_rows(rows: list[dict]) -> list[dict]:
    """Mean over scenes of every (method, setting, protocol); keeps first-seen order."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["setting"], r["protocol"]), []).append(r)
    out = []
    for (method, setting, proto), rs in groups.items():
        agg: dict[str, Any] = {
            "scene": "mean",
            "method": method,
            "setting": setting,
            "protocol": proto,
            "scenes": len(rs),
            "views": sum(int(r["views"]) for r in rs),
            "depth_scale": rs[0]["depth_scale"],
        }
        aligns = sorted({str(r["pose_align"]) for r in rs if r.get("pose_align")})
        if aligns:
            agg["pose_align"] = "/".join(aligns)
        surf = [m.key for m in SURFACE_METRICS if any(m.key in r for r in rs)]
        for key in [m.key for m in METRICS] + list(POSE_METRICS) + surf:
            vals = [_num(r.get(key)) for r in rs]
            vals = [v for v in vals if v is not None]
            agg[key] = sum(vals) / len(vals) if vals else None
        out.append(agg)
    return out


CSV_FIELDS = (
    ["scene", "method", "setting", "protocol", "scenes", "views", "depth_scale"]
    + [m.key for m in METRICS]
    + list(POSE_METRICS)
)


def _surface_cols(rows: list[dict]) -> list[Metric]:
    return [m for m in SURFACE_METRICS if any(m.key in r for r in rows)]


def rows_to_csv(rows: list[dict]) -> str:
    """CSV text; a missing/unavailable value is an empty cell (never 0). The surface columns
    appear when a row carries them (DTU)."""
    buf = io.StringIO()
    fields = list(CSV_FIELDS) + [m.key for m in _surface_cols(rows)]
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    numeric = set(fields[7:])
    for r in rows:
        row = {}
        for k in fields:
            if k in numeric:
                n = _num(r.get(k))
                row[k] = "" if n is None else repr(n)
            else:
                row[k] = r.get(k, "")
        w.writerow(row)
    return buf.getvalue()


def write_csv(path: str | Path, rows: list[dict]) -> Path:
    path = Path(path)
    atomic_write_text(path, rows_to_csv(rows))
    return path


def format_value(v: Any, decimals: int) -> str:
    n = _num(v)
    return "n/a" if n is None else f"{n:.{decimals}f}"


def _metric_header(m: Metric, depth_unit: str) -> str:
    h = f"{m.header} ({depth_unit})" if m.key == "rmse" else m.header
    return f"{h} {'↑' if m.higher_is_better else '↓'}"


def _protocol_tables(agg: list[dict], depth_unit: str) -> list[str]:
    """One table per protocol: method / setting rows, the metrics any row has (LPIPS always)."""
    lines: list[str] = []
    for proto in ("input", "test"):
        rs = [r for r in agg if r["protocol"] == proto]
        if not rs:
            continue
        cols = [m for m in METRICS if any(_num(r.get(m.key)) is not None for r in rs) or m.key == "lpips"]
        cols += _surface_cols(rs)
        lines += [
            f"## {PROTOCOL_TITLES[proto]}",
            "",
            "| Method | Setting | Scenes | " + " | ".join(_metric_header(m, depth_unit) for m in cols) + " |",
            "|---|---|---:|" + "---:|" * len(cols),
        ]
        for r in rs:
            cells = [format_value(r.get(m.key), m.decimals) for m in cols]
            lines.append(f"| {r['method']} | {r['setting']} | {r['scenes']} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _pose_table(agg: list[dict]) -> list[str]:
    """The context poses (the same for both protocols): one row per method and setting."""
    pose, seen = [], set()
    for r in agg:
        if _num(r.get("rot_err_deg_mean")) is not None and (r["method"], r["setting"]) not in seen:
            seen.add((r["method"], r["setting"]))
            pose.append(r)
    if not pose:
        return []
    lines = [
        "## Context camera poses",
        "",
        "| Method | Setting | Alignment | Rot. err. mean (°) ↓ | Rot. err. max (°) ↓ | "
        "Trans. err. mean ↓ | Trans. err. max ↓ |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for r in pose:
        lines.append(
            f"| {r['method']} | {r['setting']} | {r.get('pose_align') or 'n/a'} | "
            + " | ".join(format_value(r.get(k), 3 if k.startswith("rot") else 4) for k in POSE_METRICS)
            + " |"
        )
    return lines + [""]


def _per_scene_table(per_scene: list[dict], depth_unit: str) -> list[str]:
    pcols = list(METRICS) + _surface_cols(per_scene)
    lines = [
        "## Per scene",
        "",
        "| Scene | Setting | Protocol | " + " | ".join(_metric_header(m, depth_unit) for m in pcols) + " |",
        "|---|---|---|" + "---:|" * len(pcols),
    ]
    for r in per_scene:
        lines.append(
            f"| {r['scene']} | {r['setting']} | {r['protocol']} | "
            + " | ".join(format_value(r.get(m.key), m.decimals) for m in pcols)
            + " |"
        )
    return lines + [""]


def markdown_tables(
    agg: list[dict],
    *,
    title: str,
    depth_unit: str,
    depth_scale_note: str,
    lpips_note: str | None,
    per_scene: list[dict] | None = None,
    notes: list[str] = (),
    surface_note: str | None = None,
) -> str:
    """Paper-style Markdown: one table per protocol (rows: method / setting), a pose table, and
    optionally a per-scene table. ``lpips_note``: why LPIPS is unavailable (None: it is).
    Rows carrying the DTU Chamfer keys get its columns (n/a when None); ``surface_note`` says how
    it was computed or why it is unavailable."""
    lines = [f"# {title}", ""] + _protocol_tables(agg, depth_unit) + _pose_table(agg)
    lines += [f"Depth scale policy: {depth_scale_note}", ""]
    lines.append("LPIPS: VGG (v0.1)." if lpips_note is None
                 else f"LPIPS: unavailable ({lpips_note}); shown as n/a, never as 0.")
    if surface_note is not None:
        lines += ["", f"Surface (DTU Chamfer, mm): {surface_note}"]
    for n in notes:
        lines += ["", n]
    lines.append("")
    if per_scene:
        lines += _per_scene_table(per_scene, depth_unit)
    return "\n".join(lines)


def merge_runs(eval_dirs: list[str | Path], out_dir: str | Path, *, title: str | None = None) -> list[dict]:
    """One paper-style table from several ``voxeltto eval`` outputs (e.g. methods or checkpoints,
    each labelled by its ``--method``): ``combined.md``, ``combined.csv`` and ``combined.json`` in
    ``out_dir``. The runs must share the dataset; rows keep the runs' order. Returns the rows."""
    rows: list[dict] = []
    metas = []
    for d in eval_dirs:
        p = Path(d) / "aggregate.json"
        if not p.is_file():
            raise InputError(f"{d}: no aggregate.json (not a voxeltto eval output folder)")
        data = json.loads(p.read_text(encoding="utf-8"))
        metas.append(data)
        rows += load_aggregate(p)
    if not metas:
        raise InputError("merge_runs: no eval folders given")
    datasets = {m.get("dataset") for m in metas}
    if len(datasets) > 1:
        raise InputError(f"merge_runs: the runs are on different datasets {sorted(map(str, datasets))}")
    keys = [(r["method"], r["setting"], r["protocol"]) for r in rows]
    if len(set(keys)) != len(keys):
        raise InputError("merge_runs: two runs have the same method and setting; label them with --method")
    notes = sorted({m.get("depth_scale_note") or "" for m in metas})
    lp = sorted({m.get("lpips_unavailable") for m in metas if m.get("lpips_unavailable")})
    sn = sorted({m.get("surface_note") for m in metas if m.get("surface_note")})
    out = Path(out_dir)
    write_json(out / "combined.json", {"rows": rows, "sources": [str(d) for d in eval_dirs]})
    write_csv(out / "combined.csv", rows)
    md = markdown_tables(
        rows,
        title=title or f"Comparison on {next(iter(datasets))}",
        depth_unit=metas[0].get("depth_unit", "gt units"),
        depth_scale_note=" / ".join(notes),
        lpips_note="; ".join(lp) if lp else None,
        surface_note=" / ".join(sn) if sn else None,
    )
    atomic_write_text(out / "combined.md", md)
    return rows
