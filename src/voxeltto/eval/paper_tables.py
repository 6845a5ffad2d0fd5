"""The paper's Tables 1-5 in the paper's layout, from ``voxeltto eval`` runs, with the paper's own rows.

    voxeltto eval --paper-tables out/eval-replica out/eval-tnt out/eval-dtu out/abl-* --out out/tables

Each folder given is an evaluation (``eval.json`` + ``aggregate.json``) or an ablation
(``ablation.json``, :mod:`voxeltto.eval.ablations`). The tables, as the paper prints them
(``voxeltto_paper.tex``, § Experiments):

1. RGB NVS: Replica and TAT side by side, input and test views, PSNR / SSIM / LPIPS;
2. depth NVS: a Replica block and a TAT block, input and test views, RMSE (cm), Rel (%),
   delta < 1.05 / 1.10 / 1.25 (%);
3. camera poses: Replica and TAT, rotation (degrees) and translation (the cameras' units, m for
   Replica), mean and max;
4. DTU Chamfer distances: Acc. / Comp. / Overall (mm), of the input views' fused rendered depth;
5. the ablation groups (Gaussian splits, renderer, voxel size, depth loss) on Replica test views,
   the columns of Table 2 with PSNR / SSIM / LPIPS before them.

Our rows are labelled ``method: setting`` (one per setting an evaluation ran, e.g. ``w/o TTO`` and
``TTO 20`` under ``--protocol paper``); a dataset no run covers is ``n/a``, never 0. Rel and the
deltas are fractions in the runs and percentages here; RMSE is in the run's depth unit (cm for the
metric datasets). The paper's rows (``Ours (w/o TTO)``, ``Ours``; all of Table 5 and 4) come
after ours, marked "paper". Under each table a line says which runs (dataset, scenes, preset,
weights, protocol) made our rows.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from voxeltto.core.errors import InputError

from .tables import load_aggregate

__all__ = ["PAPER_ROWS", "ABLATION_GROUPS", "RunInfo", "load_runs", "paper_tables_markdown"]

# Table 1 (tab:nvs_quantitative): {dataset: {row: (input P, S, L, test P, S, L)}}
_T1 = {
    "replica": {"Ours (w/o TTO)": (29.28, 0.890, 0.174, 25.83, 0.827, 0.196),
                "Ours": (29.91, 0.896, 0.170, 28.54, 0.876, 0.172)},
    "tanks_temples": {"Ours (w/o TTO)": (23.74, 0.767, 0.247, 14.71, 0.485, 0.475),
                      "Ours": (20.89, 0.656, 0.347, 19.23, 0.565, 0.391)},
}
# Table 2 (tab:depth_nvs_quantitative): (input RMSE, Rel, d1.05, d1.10, d1.25, test ...)
_T2 = {
    "replica": {"Ours (w/o TTO)": (7.394, 0.777, 98.57, 99.22, 99.66, 9.032, 1.115, 98.14, 98.83, 99.38),
                "Ours": (6.167, 0.688, 98.66, 99.29, 99.72, 6.945, 0.866, 98.86, 99.24, 99.58)},
    "tanks_temples": {
        "Ours (w/o TTO)": (82.07, 2.079, 96.35, 97.45, 98.49, 63.93, 7.035, 52.39, 78.84, 95.44),
        "Ours": (90.63, 2.875, 90.12, 95.83, 98.15, 46.22, 3.235, 86.75, 95.16, 98.33)},
}
# Table 3 (tab:pose_quantitative): (rot mean, rot max, trans mean, trans max)
_T3 = {
    "replica": {"Ours (w/o TTO)": (0.301, 0.494, 0.006, 0.014), "Ours": (0.220, 0.316, 0.002, 0.006)},
    "tanks_temples": {"Ours (w/o TTO)": (1.636, 2.040, 0.047, 0.145), "Ours": (0.262, 0.356, 0.020, 0.057)},
}
# Table 4 (tab:surface_alignment): (Acc., Comp., Overall) in mm
_T4 = {"VoxelTTO (wo. TTO)": (5.556, 9.159, 7.357), "VoxelTTO (Camera Enc.)": (3.719, 4.853, 4.286),
       "VoxelTTO": (2.952, 3.880, 3.416)}
# Table 5 (tab:ablation_studies): (group, setting, PSNR, SSIM, LPIPS, RMSE cm, AbsRel %, d1.05, d1.10, d1.25)
_T5 = [
    ("Number of Gaussian Splits", "1", 27.82, 0.866, 0.172, 8.09, 0.94, 98.71, 99.10, 99.47),
    ("Number of Gaussian Splits", "2 (Ours)", 28.54, 0.876, 0.172, 6.95, 0.87, 98.87, 99.24, 99.59),
    ("Number of Gaussian Splits", "4", 28.35, 0.876, 0.179, 7.21, 0.86, 98.93, 99.24, 99.54),
    ("Stochastic Solid Volume Rendering", "V-V (Ours)", 28.54, 0.876, 0.172, 6.95, 0.87, 98.87, 99.24, 99.59),
    ("Stochastic Solid Volume Rendering", "V-R", 27.11, 0.865, 0.188, 12.01, 1.24, 97.96, 98.62, 99.15),
    ("Stochastic Solid Volume Rendering", "R-R", 21.52, 0.774, 0.269, 27.58, 4.05, 87.76, 95.11, 97.10),
    ("Stochastic Solid Volume Rendering", "R-V", 22.37, 0.798, 0.260, 15.82, 3.04, 89.32, 97.03, 98.66),
    ("Voxel Size", "0.0015", 29.34, 0.891, 0.142, 6.62, 0.83, 99.04, 99.36, 99.64),
    ("Voxel Size", "0.002 (Ours)", 28.54, 0.876, 0.172, 6.95, 0.87, 98.87, 99.24, 99.59),
    ("Voxel Size", "0.003", 26.78, 0.856, 0.211, 9.45, 1.18, 98.32, 98.88, 99.32),
    ("Voxel Size", "0.005", 23.44, 0.798, 0.290, 15.22, 2.45, 93.17, 97.15, 98.47),
    ("Depth Loss", "Ours", 28.54, 0.876, 0.172, 6.95, 0.87, 98.87, 99.24, 99.59),
    ("Depth Loss", "No L_depth", 28.25, 0.873, 0.171, 7.49, 0.94, 98.67, 99.10, 99.53),
]
PAPER_ROWS: dict[str, Any] = {"table1": _T1, "table2": _T2, "table3": _T3, "table4": _T4, "table5": _T5}
ABLATION_GROUPS = {"gaussians_per_voxel": "Number of Gaussian Splits",
                   "renderer": "Stochastic Solid Volume Rendering", "voxel_size": "Voxel Size",
                   "depth_loss": "Depth Loss"}
_DATASETS = (("replica", "Replica"), ("tanks_temples", "TAT"))
_RGB = ("psnr", "ssim", "lpips")
_DEPTH = ("rmse", "abs_rel", "delta_1.05", "delta_1.10", "delta_1.25")
_PERCENT = {"abs_rel", "delta_1.05", "delta_1.10", "delta_1.25"}  # fractions in the runs, % in the paper
_DEC = {"psnr": 2, "ssim": 3, "lpips": 3, "rmse": 3, "abs_rel": 3, "delta_1.05": 2, "delta_1.10": 2,
        "delta_1.25": 2, "rot_err_deg_mean": 3, "rot_err_deg_max": 3, "trans_err_mean": 3,
        "trans_err_max": 3, "chamfer_acc": 3, "chamfer_comp": 3, "chamfer_overall": 3}


@dataclass
class RunInfo:
    """One evaluation folder: its dataset, aggregate rows and what made them."""

    path: Path
    dataset: str
    rows: list[dict]
    depth_unit: str
    made_by: str  # "<dataset>, N scenes, preset P, weights W, protocol X"


def _read_json(p: Path) -> dict:
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{p}: unreadable ({e})") from None
    if not isinstance(data, dict):
        raise InputError(f"{p}: not a JSON object")
    return data


def load_runs(folders: list[str | Path]) -> tuple[list[RunInfo], list[dict]]:
    """(evaluations, ablations) from ``voxeltto eval`` / ``eval --ablation`` output folders; anything
    else is refused (:class:`InputError`) before a table is made."""
    runs, ablations = [], []
    for f in folders:
        d = Path(f)
        if (d / "ablation.json").is_file():
            a = _read_json(d / "ablation.json")
            if a.get("study") not in ABLATION_GROUPS or not isinstance(a.get("rows"), list):
                raise InputError(f"{d}: ablation.json names no known study ({sorted(ABLATION_GROUPS)})")
            ablations.append({**a, "path": str(d)})
            continue
        if not (d / "aggregate.json").is_file() or not (d / "eval.json").is_file():
            raise InputError(f"{d}: neither a voxeltto eval folder (eval.json, aggregate.json) nor an "
                             "ablation folder (ablation.json)")
        agg = _read_json(d / "aggregate.json")
        ev = _read_json(d / "eval.json")
        rows = load_aggregate(d / "aggregate.json")
        opt = ev.get("options", {})
        proto = (ev.get("protocol") or {}).get("name", opt.get("protocol", "?"))
        made = (f"{agg.get('dataset')}, {len(ev.get('scenes', []))} scene(s), preset {opt.get('preset')}, "
                f"weights {opt.get('weights') or 'bundled'}, protocol {proto}")
        runs.append(RunInfo(d, str(agg.get("dataset")), rows, str(agg.get("depth_unit", "gt units")), made))
    if not runs and not ablations:
        raise InputError("no runs given")
    return runs, ablations


def _fmt(v: Any, key: str) -> str:
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
        return "n/a"
    return f"{v * (100.0 if key in _PERCENT else 1.0):.{_DEC.get(key, 3)}f}"


def _paper_fmt(v: float, key: str) -> str:
    return f"{v:.{_DEC.get(key, 3)}f}"


def _ours(runs: list[RunInfo], dataset: str) -> dict[str, dict[str, dict]]:
    """{label: {protocol: row}} of the runs on ``dataset`` (label "method: setting")."""
    out: dict[str, dict[str, dict]] = {}
    for r in runs:
        if r.dataset != dataset:
            continue
        for row in r.rows:
            out.setdefault(f"{row['method']}: {row['setting']}", {})[row["protocol"]] = row
    return out


def _made_by(runs: list[RunInfo], datasets: tuple[str, ...]) -> str:
    used = [r.made_by for r in runs if r.dataset in datasets]
    return "Our rows: " + ("; ".join(used) if used else "no run on these datasets (n/a)") + "."


def _table1(runs: list[RunInfo]) -> list[str]:
    head = ["## Table 1: RGB novel-view synthesis (input and test views)", "",
            "| Method | " + " | ".join(f"{n} {p} {m}" for _, n in _DATASETS for p in ("input", "test")
                                       for m in ("P↑", "S↑", "L↓")) + " |",
            "|---|" + "---:|" * 12]
    ours = {d: _ours(runs, d) for d, _ in _DATASETS}
    labels = list(dict.fromkeys(lab for d, _ in _DATASETS for lab in ours[d]))
    lines = []
    for lab in labels:
        cells = [_fmt(ours[d].get(lab, {}).get(p, {}).get(k), k) for d, _ in _DATASETS
                 for p in ("input", "test") for k in _RGB]
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    for name in ("Ours (w/o TTO)", "Ours"):
        cells = [_paper_fmt(v, k) for d, _ in _DATASETS for v, k in zip(_T1[d][name], _RGB * 2)]
        lines.append(f"| paper: {name} | " + " | ".join(cells) + " |")
    return head + lines + ["", _made_by(runs, ("replica", "tanks_temples")) + " Paper rows: Table 1 of the "
                           "paper (DA3-GIANT VFM, its trained head).", ""]


def _table2(runs: list[RunInfo]) -> list[str]:
    lines = ["## Table 2: depth novel-view synthesis (input and test views)", "",
             "| Method | " + " | ".join(f"{p} {m}" for p in ("input", "test")
                                        for m in ("RMSE↓", "Rel (%)↓", "δ1.05 (%)↑", "δ1.10 (%)↑",
                                                  "δ1.25 (%)↑")) + " |",
             "|---|" + "---:|" * 10]
    units = []
    for d, name in _DATASETS:
        lines.append(f"| *{name}* |" + " |" * 10)
        for lab, rows in _ours(runs, d).items():
            cells = [_fmt(rows.get(p, {}).get(k), k) for p in ("input", "test") for k in _DEPTH]
            lines.append(f"| {lab} | " + " | ".join(cells) + " |")
        for pname in ("Ours (w/o TTO)", "Ours"):
            lines.append(f"| paper: {pname} | " + " | ".join(_paper_fmt(v, k) for v, k in
                                                             zip(_T2[d][pname], _DEPTH * 2)) + " |")
        units += [f"{name} RMSE in {r.depth_unit}" for r in runs if r.dataset == d]
    unit = ("; ".join(sorted(set(units))) if units else "RMSE in the runs' depth units") + \
        " (the paper: cm)."
    return lines + ["", _made_by(runs, ("replica", "tanks_temples")) + f" {unit} Paper rows: Table 2.", ""]


def _table3(runs: list[RunInfo]) -> list[str]:
    keys = ("rot_err_deg_mean", "rot_err_deg_max", "trans_err_mean", "trans_err_max")
    lines = ["## Table 3: camera poses", "",
             "| Method | " + " | ".join(f"{n} {m}" for _, n in _DATASETS
                                        for m in ("Rot (°) mean↓", "Rot (°) max↓", "Trans mean↓",
                                                  "Trans max↓")) + " |",
             "|---|" + "---:|" * 8]
    ours = {d: _ours(runs, d) for d, _ in _DATASETS}
    for lab in dict.fromkeys(lab for d, _ in _DATASETS for lab in ours[d]):
        cells = []
        for d, _ in _DATASETS:
            rows = ours[d].get(lab, {})
            row = rows.get("input") or rows.get("test") or {}
            cells += [_fmt(row.get(k), k) for k in keys]
        if any(c != "n/a" for c in cells):
            lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    for name in ("Ours (w/o TTO)", "Ours"):
        lines.append(f"| paper: {name} | " + " | ".join(_paper_fmt(v, k) for d, _ in _DATASETS
                                                        for v, k in zip(_T3[d][name], keys)) + " |")
    return lines + ["", _made_by(runs, ("replica", "tanks_temples")) + " Translation in the given cameras' "
                    "units (the paper: m). Paper rows: Table 3.", ""]


def _table4(runs: list[RunInfo]) -> list[str]:
    keys = ("chamfer_acc", "chamfer_comp", "chamfer_overall")
    lines = ["## Table 4: DTU Chamfer distance (mm)", "", "| Method | Acc.↓ | Comp.↓ | Overall↓ |",
             "|---|---:|---:|---:|"]
    for lab, rows in _ours(runs, "dtu").items():
        row = rows.get("input") or rows.get("test") or {}  # the cloud fused from the input views
        lines.append(f"| {lab} | " + " | ".join(_fmt(row.get(k), k) for k in keys) + " |")
    for name, vals in _T4.items():
        lines.append(f"| paper: {name} | " + " | ".join(_paper_fmt(v, k) for v, k in zip(vals, keys)) + " |")
    return lines + ["", _made_by(runs, ("dtu",)) + " Ours: the rendered depth of the input views fused and "
                    "scored (voxeltto.eval.surface; the paper does not say which views). Paper rows: "
                    "Table 4.", ""]


def _ablation_row(rows: list[dict], variant: str) -> dict:
    """The test-view row of one variant: its TTO setting when it ran one, else its first."""
    mine = [r for r in rows if r.get("variant") == variant and r.get("protocol") == "test"]
    tto = [r for r in mine if "TTO" in str(r.get("setting")) and not str(r.get("setting")).startswith("w/o")]
    return (tto or mine or [{}])[-1]


def _table5(ablations: list[dict]) -> list[str]:
    keys = _RGB + _DEPTH
    lines = ["## Table 5: ablations (test views)", "",
             "| Experiment | Setting | PSNR↑ | SSIM↑ | LPIPS↓ | RMSE↓ | AbsRel (%)↓ | δ1.05 (%)↑ | "
             "δ1.10 (%)↑ | δ1.25 (%)↑ |", "|---|---|" + "---:|" * 8]
    made = []
    for group_key, group in ABLATION_GROUPS.items():
        for a in (a for a in ablations if a["study"] == group_key):
            for v in a.get("variants", []):
                row = _ablation_row(a["rows"], v["name"])
                cells = " | ".join(_fmt(row.get(k), k) for k in keys)
                lines.append(f"| {group} | {v['name']} | {cells} |")
            made.append(f"{group_key} ({a['path']}: {len(a.get('variants', []))} variants)")
        for g, s, *vals in (r for r in _T5 if r[0] == group):
            cells = " | ".join(_paper_fmt(v, k) for v, k in zip(vals, keys))
            lines.append(f"| {g} | paper: {s} | {cells} |")
    note = "Our rows: " + ("; ".join(made) if made else "no ablation run (n/a)") + \
        ", each variant's test-view row of its TTO setting. Paper rows: Table 5 (Replica, RMSE in cm)."
    return lines + ["", note, ""]


def paper_tables_markdown(runs: list[RunInfo], ablations: list[dict]) -> str:
    """Tables 1-5 as Markdown (module doc)."""
    lines = ["# The paper's tables", "",
             "Our rows first, the paper's own after them (\"paper: ...\"); n/a where no run covers a "
             "cell.", ""]
    lines += _table1(runs) + _table2(runs) + _table3(runs) + _table4(runs) + _table5(ablations)
    return "\n".join(lines)
