"""The evaluation runner behind ``voxeltto eval``: dataset -> scenes -> settings x protocols -> files.

    opts = EvalOptions(dataset="replica", root="data/Replica", preset="tiny", weights="random")
    summary = run_eval(opts, "out/eval")

For every scene: frames are split (:func:`protocols.select_frames`, seeded), context and test
views loaded at the model's input size (ground-truth depth resized by nearest pixel), every
setting evaluated (:func:`protocols.evaluate_scene`). Written into ``out_dir`` (each file atomic):

* ``scenes/<scene>.json``: split, per-view metrics, pose errors, timings, per setting;
* ``per_scene.csv`` / ``aggregate.csv`` / ``aggregate.json``: the rows of :mod:`eval.tables`;
* ``tables.md``: the paper-style Markdown tables;
* ``runtime.json`` + ``figures/runtime.png``: seconds per module and setting (mean per scene);
* with ``sweep`` iterations: ``sweep.json`` / ``sweep.csv`` + ``figures/tto_sweep.png``;
* ``eval.json``: options, LPIPS status, frame selection and the list of files.

``protocol="paper"`` (``voxeltto eval --protocol paper``) evaluates the paper's route with the
paper's protocol (:mod:`eval.protocols`): PAPER_CHOICES as model overrides, one first-camera
alignment for every row, a "w/o TTO" row that is the frozen VFM's prediction (also the sweep's
iteration 0), and a longest side of 518 px (``process_res``).

DTU (``dataset="dtu"``) adds the surface metric of :mod:`eval.surface` to every protocol: DTU
Chamfer accuracy / completeness / overall (mm) of the fused rendered depth, with the official
evaluation data from ``dtu_eval_root`` or found beside the scenes; ``None`` (n/a) plus the reason
when it is absent.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from voxeltto import pipeline
from voxeltto.core.distributed import (
    DistInfo,
    all_gather_object,
    barrier,
    init_distributed,
    shutdown_distributed,
)
from voxeltto.core.errors import ConfigError, InputError, VoxelTTOWarning
from voxeltto.core.timing import StageTimer
from voxeltto.data.datasets import get_dataset
from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.outdir import claim_output_dir

from . import notes, tables
from .figures import plot_runtime, plot_tto_sweep, require_matplotlib
from .notes import DEFAULT_ALIGN_NOTE, PAPER_ALIGN_NOTE, TNT_DEPTH_NOTE
from .options import EvalOptions, effective_process_res, load_lpips, make_backend, model_overrides_for
from .protocols import (
    CAMERA_ENC,
    DEPTH_UNITS,
    WITHOUT_TTO,
    ProtocolConfig,
    Setting,
    evaluate_scene,
    frame_selection_for,
    paper_mismatches,
    parse_settings,
)
from .runtime import model_timer, runtime_breakdown
from .scenes import load_scene
from .surface import SurfaceConfig, dtu_surface_for_scene, find_dtu_eval_root
from .sweep import strip_result, sweep_csv, tto_sweep

__all__ = ["run_eval"]


@dataclass
class _Run:
    """What one evaluation run is set up with (:func:`_prepare`)."""

    opts: EvalOptions
    settings: list[Setting]
    cfg: ProtocolConfig
    unit: str
    reader: Any
    scenes: list[str]
    sel: Any
    backend: Any
    lpips_net: Any
    lpips_reason: str | None
    timer: StageTimer
    surface_cfg: SurfaceConfig | None = None
    surface_root: Path | None = None
    surface_root_error: str | None = None


@dataclass
class _Results:
    """What the scene loop produced (:func:`_evaluate_scenes`)."""

    scene_results: list[dict] = field(default_factory=list)
    rows: list[dict] = field(default_factory=list)
    loaded: list[tuple] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    surface_status: dict[str, dict] = field(default_factory=dict)
    surface_failures: list[str] = field(default_factory=list)
    runtime: dict[str, dict[str, float]] = field(default_factory=dict)  # setting -> module -> s/scene


def run_eval(opts: EvalOptions, out_dir: str | Path, *, backend=None) -> dict | None:
    """Evaluate ``opts.dataset`` and write every output into ``out_dir`` (see the module docstring).
    Returns the ``eval.json`` summary.

    Under ``torchrun`` (``WORLD_SIZE`` > 1: gloo on the CPU, NCCL on GPUs) the scenes are spread
    over the ranks (scene i on rank i mod world), each rank writes its ``scenes/<scene>.json``, the
    results are gathered on rank 0, which writes the tables exactly as one process would (same
    rows in the same order); the other ranks return None. ``out_dir`` must be shared by the ranks.
    """
    info = init_distributed(opts.device if opts.device in ("cpu", "cuda") else "auto")
    try:
        return _run_eval(opts, Path(out_dir), backend, info)
    finally:
        shutdown_distributed(info)


def _run_eval(opts: EvalOptions, out: Path, backend, info: DistInfo) -> dict | None:
    t_all = time.perf_counter()
    if info.enabled and opts.sweep:
        raise ConfigError("the TTO sweep runs in one process: drop sweep (--sweep) under torchrun",
                          param="sweep")
    run = _prepare(opts, backend)
    if info.is_main:  # new, empty or an earlier eval folder; then ours from the first file on
        claim_output_dir(out, command="eval", inputs=[opts.root, opts.dtu_eval_root])
    barrier(info)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    res = _gather(run, _evaluate_scenes(run, out, info), info)
    if not info.is_main:
        return None
    files, note = _write_tables(run, res, out)
    summary = {
        "options": {k: v for k, v in dataclasses.asdict(opts).items() if k != "progress"},
        "settings": [dataclasses.asdict(s) for s in run.settings],
        "frame_selection": run.sel.to_dict(),
        "protocol": {
            **run.cfg.to_dict(),
            "name": opts.protocol,
            "process_res": effective_process_res(opts),
            "model_overrides": model_overrides_for(opts),
            "pose_alignment": note["align"],
            "without_tto": f"{WITHOUT_TTO}: the frozen VFM's prediction (no TTO step)"
            if opts.protocol == "paper" else "no-tto: the frozen VFM's prediction (no TTO step)",
        },
        "lpips": {"available": run.lpips_net is not None, "reason": run.lpips_reason},
        "surface": None
        if run.surface_cfg is None
        else {
            "eval_root": None if run.surface_root is None else str(run.surface_root),
            "config": run.surface_cfg.to_dict(),
            "scenes": res.surface_status,
            "note": note["surface"],
        },
        "scenes": [r["scene"] for r in res.scene_results],
        "ranks": info.world_size,  # torchrun processes the scenes were spread over
        "skipped": res.skipped,
        "files": files,
        "seconds": time.perf_counter() - t_all,
    }
    tables.write_json(out / "eval.json", summary)
    return summary


def _prepare(opts: EvalOptions, backend) -> _Run:
    """Check the options, open the dataset, choose its scenes and build the model: everything that
    can fail before hours of evaluation."""
    opts.validate()
    if opts.figures:
        require_matplotlib()  # fail before hours of evaluation, not after
    settings = parse_settings(opts.settings, opts.tto_steps, opts.protocol)
    if opts.protocol == "paper" and opts.dataset == "dtu" and not any(s.camera_enc for s in settings):
        # the paper's DTU table has a "Camera Enc." row: the VFM conditioned on the context cameras
        settings.insert(1 if settings and not settings[0].uses_tto else 0, Setting(CAMERA_ENC, None, True))
    rmse_factor, unit = DEPTH_UNITS.get(opts.dataset, (1.0, "gt units"))
    cfg = ProtocolConfig(renderer=opts.renderer, depth_scale=opts.depth_scale, max_depth=opts.max_depth,
                         rmse_factor=rmse_factor, depth_unit=unit,
                         no_tto_align="umeyama" if opts.protocol == "paper" else "umeyama_axes")
    reader = get_dataset(opts.dataset, opts.root, **opts.dataset_kwargs)
    all_scenes = reader.scenes()
    if not all_scenes:
        raise InputError(f"{opts.dataset}: no scenes under {opts.root}")
    scenes = list(opts.scenes) if opts.scenes else all_scenes
    unknown = [s for s in scenes if s not in all_scenes]
    if unknown:
        raise InputError(f"{opts.dataset}: unknown scene(s) {unknown[:5]}; available: {all_scenes[:10]}")
    sel = frame_selection_for(opts.dataset, n_context=opts.n_context, n_test=opts.n_test, window=opts.window)
    if backend is None:
        backend = make_backend(opts.preset, opts.weights, opts.device, model_overrides_for(opts))
    elif opts.protocol == "paper":  # a backend built elsewhere must be on the paper's route
        # the TTO settings the backend runs (VoxelTTOBackend.tto: its route's), else its model's
        tto_cfg = getattr(backend, "tto", None) or getattr(
            getattr(getattr(backend, "model", None), "cfg", None), "tto", None)
        bad = paper_mismatches(tto_cfg) if tto_cfg is not None else {}
        if bad:
            raise ConfigError("protocol 'paper': the backend's TTO config is not the paper's in "
                              + ", ".join(f"{k}={v!r} (paper: {p!r})" for k, (v, p) in bad.items())
                              + "; build it with eval.options.model_overrides_for(opts)", param="protocol")
    lpips_net, lpips_reason = load_lpips(opts.lpips, opts.lpips_weights, opts.device or "cpu")
    model = getattr(backend, "model", None)  # module timings need the real model; fakes have none
    timer = model_timer(model) if model is not None else StageTimer()
    run = _Run(opts, settings, cfg, unit, reader, scenes, sel, backend, lpips_net, lpips_reason, timer)
    if opts.dataset == "dtu":
        run.surface_cfg = SurfaceConfig.from_dict(dict(opts.surface)) if opts.surface else SurfaceConfig()
        try:
            run.surface_root = find_dtu_eval_root(opts.root, opts.dtu_eval_root)
        except ValueError as e:
            run.surface_root_error = str(e)
            warnings.warn(f"DTU Chamfer unavailable: {e}", VoxelTTOWarning, stacklevel=2)
    return run


def _evaluate_scenes(run: _Run, out: Path, info: DistInfo) -> _Results:
    """Every setting on this rank's scenes; one ``scenes/<scene>.json`` each. Scenes that cannot be
    split as asked are skipped with a warning. ``runtime`` holds sums over the scenes here."""
    opts, backend = run.opts, run.backend
    res = _Results()
    warmed = False
    mine = run.scenes[info.rank::info.world_size]
    for scene in tqdm(mine, desc=f"eval {opts.dataset}", disable=not opts.progress or not info.is_main):
        try:
            ctx, test, record = load_scene(run.reader, opts.dataset, scene, run.sel, opts.seed, backend,
                                           effective_process_res(opts))
        except ValueError as e:  # e.g. fewer frames than context views: say so, go on
            res.skipped[scene] = str(e)
            warnings.warn(f"{opts.dataset}/{scene} skipped: {e}", VoxelTTOWarning, stacklevel=2)
            continue
        res.loaded.append((scene, ctx, test))
        if not warmed:  # one-time costs (allocator, lazy init) must not land in the first timing
            dev = backend.device
            backend.predict(ctx.images.to(dev))
            if any(st.uses_tto for st in run.settings) and len(ctx) >= 2:  # the first backward's set-up too
                backend.optimize(ctx.images.to(dev), ctx.cameras.to(dev), 1, progress=False)
            warmed = True
        one = {"scene": scene, "split": record, "settings": []}
        surface = None
        if run.surface_cfg is not None:
            surface = dtu_surface_for_scene(run.surface_root, run.surface_root_error, scene, run.surface_cfg)
            one["surface"] = surface.info()
            res.surface_status[scene] = one["surface"]
        for st in run.settings:
            with run.timer.active():
                r = evaluate_scene(backend, ctx, test, st, run.cfg, lpips_net=run.lpips_net, progress=False,
                                   surface=surface)
            mods = run.timer.take()
            for proto in ("input", "test"):  # e.g. nothing rendered inside the scan's box
                sm = (r.get(proto) or {}).get("surface")
                if sm is not None and not sm["available"] and one["surface"]["available"]:
                    res.surface_failures.append(f"{scene} {st.name} {proto}: {sm['reason']}")
            render_s = sum(v for k, v in r["timings_s"].items() if k.startswith("render_"))
            br = runtime_breakdown(mods, r["timings_s"]["reconstruct"], render_s, st.uses_tto)
            r["timings_s"]["modules"] = br
            acc = res.runtime.setdefault(st.name, {})
            for k, v in br.items():
                acc[k] = acc.get(k, 0.0) + v
            one["settings"].append(strip_result(r))
        tables.write_json(out / "scenes" / f"{pipeline.view_stem(scene)}.json", one)
        res.scene_results.append(one)
        res.rows += tables.scene_rows(one, opts.method)
    return res


def _gather(run: _Run, res: _Results, info: DistInfo) -> _Results:
    """All ranks' results in the scenes' order (a no-op in one process), runtime as means."""
    if info.enabled:
        parts = all_gather_object((res.scene_results, res.skipped, res.surface_status, res.surface_failures,
                                   res.runtime), info)
        order = {s: i for i, s in enumerate(run.scenes)}
        merged = _Results(loaded=res.loaded)
        merged.scene_results = sorted((r for p in parts for r in p[0]), key=lambda r: order[r["scene"]])
        merged.skipped = {s: why for s, why in sorted(((s, w) for p in parts for s, w in p[1].items()),
                                                       key=lambda x: order[x[0]])}
        merged.surface_status = {s: v for p in parts for s, v in p[2].items()}
        merged.surface_failures = [f for p in parts for f in p[3]]
        for p in parts:
            for st, d in p[4].items():
                acc = merged.runtime.setdefault(st, {})
                for k, v in d.items():
                    acc[k] = acc.get(k, 0.0) + v
        merged.rows = [row for one in merged.scene_results for row in tables.scene_rows(one, run.opts.method)]
        res = merged
    if not res.scene_results:
        raise InputError(f"{run.opts.dataset}: no scene could be evaluated: {res.skipped}")
    n = len(res.scene_results)
    res.runtime = {st: {k: v / n for k, v in d.items()} for st, d in res.runtime.items()}
    return res


def _notes(run: _Run, res: _Results) -> dict[str, str | None]:
    """The notes under the tables: {"depth", "surface", "align"}."""
    opts = run.opts
    if getattr(run.reader, "has_depth", False):
        depth = notes.depth_note(run.settings, opts.depth_scale, run.unit, run.cfg.no_tto_align)
    elif opts.dataset == "tanks_temples":
        depth = TNT_DEPTH_NOTE
    else:
        depth = f"{opts.dataset} has no ground-truth depth: RGB metrics only."
    surface = None if run.surface_cfg is None else notes.surface_note(res.surface_status, run.surface_cfg,
                                                                      run.surface_root, res.surface_failures)
    align = PAPER_ALIGN_NOTE if opts.protocol == "paper" else DEFAULT_ALIGN_NOTE
    return {"depth": depth, "surface": surface, "align": align}


def _write_sweep_and_figures(run: _Run, res: _Results, out: Path, files: dict[str, str]) -> None:
    opts = run.opts
    sweep = None
    if opts.sweep:
        sweep = tto_sweep(run.backend, res.loaded, list(opts.sweep), run.cfg, lpips_net=run.lpips_net,
                          lpips_reason=run.lpips_reason,
                          zero=WITHOUT_TTO if opts.protocol == "paper" else "tto@0")
        tables.write_json(out / "sweep.json", sweep)
        atomic_write_text(out / "sweep.csv", sweep_csv(sweep))
        files.update(sweep_json="sweep.json", sweep_csv="sweep.csv")
    if opts.figures:
        plot_runtime(res.runtime, out / "figures" / "runtime.png",
                     title=f"{opts.method} on {opts.dataset}: seconds per module ({opts.device})")
        files["runtime_figure"] = "figures/runtime.png"
        if sweep is not None:
            plot_tto_sweep(sweep, out / "figures" / "tto_sweep.png", title=f"{opts.method} on {opts.dataset}")
            files["sweep_figure"] = "figures/tto_sweep.png"


def _run_notes(run: _Run, res_px: int | None, sizes: list[tuple[int, int]], align_note: str) -> list[str]:
    """The frame selection, protocol and runtime lines of ``tables.md``."""
    opts, sel = run.opts, run.sel
    return [
        f"Frame selection: {sel.strategy}, {sel.n_context} context / "
        f"{'all listed' if sel.n_test <= 0 else sel.n_test} test views"
        + (f" in a {sel.window}-frame window" if sel.strategy == "window" else "")
        + f", seed {opts.seed}. Renderer: {opts.renderer}.",
        f"Protocol: {opts.protocol}"
        + (" (the paper's: PAPER_CHOICES TTO route, one first-camera alignment, w/o TTO = the frozen "
           "VFM's prediction, 518 px)" if opts.protocol == "paper" else "")
        + f". Pose alignment: {align_note}.",
        f"Runtime: images at a longest side of {res_px} px (ran at {', '.join(f'{h}x{w}' for h, w in sizes)}"
        + "; smaller images are not upscaled)"
        + (". The paper states 518²; non-square images keep their aspect."
           if opts.protocol == "paper" else "."),
    ]


def _write_tables(run: _Run, res: _Results, out: Path) -> tuple[dict[str, str], dict[str, str | None]]:
    """per_scene.csv, aggregate.csv/json, runtime.json, the sweep, the figures and tables.md.
    Returns ({what: file}, {"depth": note, "surface": note, "align": note})."""
    opts, unit = run.opts, run.unit
    agg = tables.aggregate_rows(res.rows)
    files = {"per_scene_csv": "per_scene.csv", "aggregate_csv": "aggregate.csv",
             "aggregate_json": "aggregate.json", "tables": "tables.md", "runtime": "runtime.json",
             "scenes": "scenes"}
    tables.write_csv(out / "per_scene.csv", res.rows)
    tables.write_csv(out / "aggregate.csv", agg)
    short_reason = None if run.lpips_reason is None else run.lpips_reason.splitlines()[0]
    note = _notes(run, res)
    tables.write_json(out / "aggregate.json", {
        "rows": agg, "dataset": opts.dataset, "depth_unit": unit, "depth_scale_note": note["depth"],
        "lpips_unavailable": short_reason, "surface_note": note["surface"],
    })
    sizes = sorted({tuple(r["split"]["size"]) for r in res.scene_results})
    res_px = effective_process_res(opts) or getattr(run.backend, "process_res", None)
    runtime = {"seconds_per_scene": res.runtime, "device": opts.device, "scenes": len(res.scene_results),
               "process_res": res_px, "sizes": [list(x) for x in sizes]}
    tables.write_json(out / "runtime.json", runtime)
    _write_sweep_and_figures(run, res, out, files)
    md = tables.markdown_tables(agg, title=f"{opts.method} on {opts.dataset}", depth_unit=unit,
                                depth_scale_note=note["depth"], lpips_note=short_reason, per_scene=res.rows,
                                notes=_run_notes(run, res_px, sizes, note["align"]),
                                surface_note=note["surface"])
    atomic_write_text(out / "tables.md", md)
    return files, note
