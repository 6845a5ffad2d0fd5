"""The TTO sweep: the metrics of one setting after each number of TTO iterations
(``sweep.json`` / ``sweep.csv``)."""

from __future__ import annotations

from typing import Literal

from voxeltto.data.views import Views

from .protocols import (
    WITHOUT_TTO,
    ProtocolConfig,
    Setting,
    evaluate_scene,
)

__all__ = ["strip_result", "sweep_csv", "tto_sweep"]


def strip_result(res: dict) -> dict:
    """A setting's result without tensors (renders are kept in memory only)."""
    out = dict(res)
    for proto in ("input", "test"):
        if out.get(proto) is not None:
            out[proto] = {k: v for k, v in out[proto].items() if k != "renders"}
    return out


def tto_sweep(
    backend,
    scenes: list[tuple[str, Views, Views | None]],
    iterations: list[int],
    cfg: ProtocolConfig,
    *,
    lpips_net=None,
    lpips_reason: str | None = None,
    progress: bool = False,
    zero: Literal["tto@0", "w/o TTO"] = "tto@0",
) -> dict:
    """Test-view LPIPS and AbsRel (mean over scenes) after 0..K TTO iterations.

    Each count is a fresh TTO run (seeded LoRA initialisation, deterministic Adam), i.e. the
    state after that many steps of one run. Iteration 0 is ``zero``: ``"tto@0"`` the TTO route
    with no step (alignment, lift and fits only) or ``"w/o TTO"`` the frozen VFM's prediction (the
    paper's "w/o TTO", aligned as ``cfg.no_tto_align`` says; the ``paper`` protocol). Scenes
    without test views use their input views (``protocol`` says which was used).
    """
    its = sorted({int(k) for k in iterations})
    proto = "test" if all(t is not None and len(t) for _, _, t in scenes) else "input"
    per_scene: dict[str, dict[str, list]] = {}
    for name, ctx, test in scenes:
        rows: dict[str, list] = {"lpips": [], "abs_rel": [], "psnr": []}
        for k in its:
            r = evaluate_scene(
                backend,
                ctx,
                test if proto == "test" else None,
                Setting(WITHOUT_TTO, None) if k == 0 and zero == WITHOUT_TTO else Setting(f"tto@{k}", k),
                cfg,
                lpips_net=lpips_net,
                progress=progress,
            )
            m = r[proto]
            for key in rows:
                rows[key].append(m.get(key))
        per_scene[name] = rows

    def mean(key: str) -> list[float | None]:
        out = []
        for j in range(len(its)):
            vals = [per_scene[s][key][j] for s in per_scene if isinstance(per_scene[s][key][j], int | float)]
            out.append(sum(vals) / len(vals) if vals else None)
        return out

    return {
        "iterations": its,
        "zero": None if 0 not in its else (
            "w/o TTO: the frozen VFM's prediction (no TTO)" if zero == WITHOUT_TTO
            else "tto@0: the TTO route with 0 steps (alignment, lift and fits, no LoRA step)"),
        "protocol": proto,
        "lpips": mean("lpips"),
        "abs_rel": mean("abs_rel"),
        "psnr": mean("psnr"),
        "lpips_unavailable": lpips_reason,
        "per_scene": per_scene,
    }


def sweep_csv(sweep: dict) -> str:
    lines = ["iterations,protocol,lpips,abs_rel,psnr"]
    for j, k in enumerate(sweep["iterations"]):
        cells = [
            ("" if sweep[key][j] is None else repr(float(sweep[key][j])))
            for key in ("lpips", "abs_rel", "psnr")
        ]
        lines.append(f"{k},{sweep['protocol']}," + ",".join(cells))
    return "\n".join(lines) + "\n"
