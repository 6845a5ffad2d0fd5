"""Figures as PNG via matplotlib (the optional ``plots`` extra): the TTO-iteration sweep and the
per-module runtime chart.

matplotlib is imported only here, with the Agg backend (no display needed); when it is missing
:func:`require_matplotlib` raises :class:`PlotDependencyMissing` saying what to install.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from voxeltto.core.errors import DependencyError
from voxeltto.io.atomic import atomic_path

__all__ = ["PlotDependencyMissing", "require_matplotlib", "plot_tto_sweep", "plot_runtime"]


class PlotDependencyMissing(DependencyError):
    """matplotlib is not installed; the message says how to get it (or to skip figures)."""


def require_matplotlib():
    """The ``matplotlib.pyplot`` module on the Agg backend, or :class:`PlotDependencyMissing`."""
    try:
        import matplotlib
    except ImportError:
        raise PlotDependencyMissing(
            "figures need matplotlib, which is not installed: pip install 'voxeltto[plots]' (or "
            "pip install matplotlib); `voxeltto eval --no-figures` skips the figures"
        ) from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    """Write ``fig`` as a PNG atomically and close it (also when writing fails)."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    finally:
        require_matplotlib().close(fig)
    return path


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and math.isfinite(v)


def plot_tto_sweep(sweep: dict, path: str | Path, *, title: str = "TTO iterations") -> Path:
    """Two panels: test-view LPIPS and AbsRel against TTO iterations (mean over scenes).

    sweep: ``{"iterations": [k...], "lpips": [v or None...], "abs_rel": [...],
    "lpips_unavailable": reason or None, "protocol": "test"}`` as
    :func:`voxeltto.eval.sweep.tto_sweep` writes.
    A metric without values is drawn as an empty panel that says why.
    """
    plt = require_matplotlib()
    from matplotlib.ticker import MaxNLocator

    its = list(sweep["iterations"])
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.2))
    what = {
        "lpips": ("LPIPS ↓", sweep.get("lpips_unavailable")),
        "abs_rel": ("AbsRel ↓", "no ground-truth depth"),
    }
    for ax, key in zip(axes, ("lpips", "abs_rel"), strict=True):
        label, why = what[key]
        vals = sweep.get(key) or []
        pts = [(k, v) for k, v in zip(its, vals, strict=False) if _finite(v)]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o")
        else:
            ax.text(
                0.5,
                0.5,
                f"unavailable:\n{(why or 'no values')[:60]}",
                ha="center",
                va="center",
                transform=ax.transAxes,
                fontsize=8,
            )
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("TTO iterations")
        ax.set_ylabel(f"{sweep.get('protocol', 'test')}-view {label}")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_runtime(
    runtime: dict[str, dict[str, float]], path: str | Path, *, title: str = "Runtime per module"
) -> Path:
    """Horizontal stacked bars, one per setting: seconds per module (mean per scene).

    runtime: ``{setting: {module: seconds}}`` in drawing order.
    """
    plt = require_matplotlib()
    settings = list(runtime)
    modules: list[str] = []
    for s in settings:
        for m in runtime[s]:
            if m not in modules:
                modules.append(m)
    fig, ax = plt.subplots(figsize=(8.0, 0.6 * len(settings) + 1.6))
    left = [0.0] * len(settings)
    cmap = plt.get_cmap("tab20")
    for j, m in enumerate(modules):
        w = [max(float(runtime[s].get(m, 0.0)), 0.0) for s in settings]
        ax.barh(settings, w, left=left, label=m, color=cmap(j % 20))
        left = [a + b for a, b in zip(left, w, strict=True)]
    ax.set_xlabel("seconds per scene")
    ax.invert_yaxis()
    ax.legend(fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
