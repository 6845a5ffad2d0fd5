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
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn
from tqdm import tqdm

from voxeltto import pipeline
from voxeltto.core.config import Config
from voxeltto.core.distributed import (
    DistInfo,
    all_gather_object,
    barrier,
    init_distributed,
    shutdown_distributed,
)
from voxeltto.core.errors import ConfigError, InputError, InputNotFoundError, VoxelTTOWarning
from voxeltto.data.datasets import get_dataset
from voxeltto.data.views import Views
from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.outdir import claim_output_dir
from voxeltto.render import RenderMode

from . import tables
from .figures import plot_runtime, plot_tto_sweep, require_matplotlib
from .protocols import (
    CAMERA_ENC,
    DEFAULT_ALIGN_NOTE,
    DEPTH_UNITS,
    PAPER_ALIGN_NOTE,
    PAPER_PROCESS_RES,
    TNT_DEPTH_NOTE,
    WITHOUT_TTO,
    EvalProtocol,
    FrameSelection,
    ProtocolConfig,
    Setting,
    evaluate_scene,
    frame_selection_for,
    paper_mismatches,
    paper_overrides,
    parse_settings,
    select_frames,
)
from .surface import SurfaceConfig, dtu_surface_for_scene, find_dtu_eval_root

__all__ = [
    "EvalOptions",
    "ModuleTimer",
    "run_eval",
    "make_backend",
    "load_lpips",
    "load_scene",
    "tto_sweep",
    "runtime_breakdown",
]


@dataclass
class EvalOptions(Config):
    """How :func:`run_eval` runs; ``voxeltto eval`` has one flag per field (``tests/test_layers.py``
    holds the two to the same defaults and choices). Invalid values raise :class:`ConfigError`
    naming the field."""

    dataset: str
    root: str
    scenes: list[str] | None = None  # None: every scene of the dataset
    preset: str | None = None
    weights: str | None = None  # a weights spec of voxeltto.build ("random": untrained)
    model_overrides: list[str] = field(default_factory=list)  # dotted VoxelTTOConfig overrides
    settings: str = "no-tto,tto"  # comma-separated: no-tto, tto, tto@<steps>, refine@<steps>
    tto_steps: int = 20
    renderer: RenderMode = "V"
    depth_scale: Literal["umeyama", "median"] = "umeyama"  # the no-TTO depth scale policy
    n_context: int | None = None  # None: the dataset's FRAME_SELECTION
    n_test: int | None = None
    window: int | None = None
    seed: int = 0
    max_depth: float | None = None
    device: str = "cpu"
    lpips: bool = True
    lpips_weights: str | None = None  # one file with trunk + heads; None: the default lookup
    sweep: list[int] | None = None  # TTO iterations of the sweep figure
    figures: bool = True
    method: str = "VoxelTTO"
    progress: bool = True
    dataset_kwargs: dict[str, Any] = field(default_factory=dict)
    dtu_eval_root: str | None = None  # DTU "MVS Data" (ObsMask/, Points/stl/); None: beside the scenes
    surface: dict[str, Any] = field(default_factory=dict)  # eval.surface.SurfaceConfig fields
    protocol: EvalProtocol = "default"
    """``default`` (ours) or ``paper``: the paper's route and tables. Under ``paper`` the model's TTO
    config gets :data:`voxeltto.tto.config.PAPER_CHOICES` (model overrides, before
    ``model_overrides``), every pose row (w/o TTO and TTO) uses the paper's first-camera alignment,
    the no-TTO setting is the "w/o TTO" row (the frozen VFM's prediction, also the sweep's 0), the
    depth-loss ablation drops the L1 and the alignment terms, and ``process_res`` defaults to 518."""
    process_res: int | None = None
    """Longest image side the model runs at, in pixels (a multiple of the patch size; smaller images
    are not upscaled); None: the preset's (504 for the DA3 presets, 84 for ``tiny``), or 518 under
    ``protocol="paper"``. The runtime chart is measured at this size."""

    def validate(self) -> EvalOptions:
        """``self`` when every field is valid, else :class:`ConfigError` / :class:`InputError`."""
        type(self).from_dict({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})  # types
        parse_settings(self.settings, self.tto_steps, self.protocol)
        ProtocolConfig(renderer=self.renderer, depth_scale=self.depth_scale)
        if self.process_res is not None and self.process_res < 28:
            raise ConfigError(f"process_res must be >= 28 px (2 patches), got {self.process_res}",
                              param="process_res")
        if self.tto_steps < 0:
            raise ConfigError(f"tto_steps must be >= 0, got {self.tto_steps}", param="tto_steps")
        if self.sweep is not None and (not self.sweep or any(int(k) < 0 for k in self.sweep)):
            raise ConfigError(f"sweep needs TTO iteration counts >= 0, got {self.sweep}", param="sweep")
        pipeline.check_device(self.device)
        if not Path(self.root).is_dir():
            raise InputNotFoundError(f"dataset root {self.root} is not a folder", param="root")
        if self.dtu_eval_root is not None and not Path(self.dtu_eval_root).is_dir():
            raise InputNotFoundError(f"dtu_eval_root {self.dtu_eval_root} is not a folder",
                                     param="dtu_eval_root")
        if self.surface:
            SurfaceConfig.from_dict(dict(self.surface))  # unknown or bad fields fail here
        return self


# ------------------------------------------------------------------------------------------------
# model, LPIPS, timing
# ------------------------------------------------------------------------------------------------
def make_backend(
    preset: str | None, weights: str | None, device: str = "cpu", overrides: list[str] | None = None
):
    """:func:`voxeltto.pipeline.load_backend` with config ``overrides`` (e.g.
    ``head.decoder.gaussians_per_voxel=1``)."""
    return pipeline.load_backend(preset, weights, device, overrides=overrides or ())


def effective_process_res(opts: EvalOptions) -> int | None:
    """The longest side the evaluation runs at: ``opts.process_res``, 518 under ``paper``, or None
    (the model's own)."""
    if opts.process_res is not None:
        return int(opts.process_res)
    return PAPER_PROCESS_RES if opts.protocol == "paper" else None


def model_overrides_for(opts: EvalOptions) -> list[str]:
    """The model overrides the evaluated model is built with: under ``paper`` PAPER_CHOICES
    (``tto.*``) first, then ``process_res`` when it is set (:func:`effective_process_res`), then the
    user's ``model_overrides`` (which therefore win; ``eval.json`` lists them all)."""
    out = paper_overrides() if opts.protocol == "paper" else []
    res = effective_process_res(opts)
    if res is not None:
        out.append(f"process_res={res}")
    return out + list(opts.model_overrides)


def load_lpips(enabled: bool = True, weights: str | None = None, device: str = "cpu"):
    """(LPIPS-VGG network or None, reason it is unavailable or None)."""
    if not enabled:
        return None, "disabled with --no-lpips"
    from voxeltto.metrics.lpips import LPIPSWeightsMissing, load_lpips_vgg

    try:
        return load_lpips_vgg(weights=weights, device=device), None
    except LPIPSWeightsMissing as e:
        return None, str(e)


class ModuleTimer:
    """Inclusive wall time of groups of sub-modules, from forward pre/post hooks.

    ``with timer.active(): ...`` records; :meth:`take` returns {group: seconds} and resets.
    Hooks stay installed only while active.
    """

    def __init__(self, groups: dict[str, list[nn.Module]], cuda: bool = False) -> None:
        self.groups = groups
        self.cuda = cuda
        self.times: dict[str, float] = {}
        self._starts: dict[int, list[float]] = {}

    @staticmethod
    def for_model(model) -> ModuleTimer:
        """Groups of a :class:`voxeltto.model.VoxelTTO` (absent parts are skipped)."""
        g: dict[str, list[nn.Module]] = {}
        vfm = getattr(model, "vfm", None)
        if vfm is not None:
            blocks = getattr(getattr(getattr(vfm, "backbone", None), "pretrained", None), "blocks", None)
            if blocks is not None:
                g["VFM ViT blocks"] = list(blocks)
            g["VFM depth head"] = [m for m in [getattr(vfm, "head", None)] if m is not None]
            g["VFM camera enc/dec"] = [
                m for m in [getattr(vfm, "cam_enc", None), getattr(vfm, "cam_dec", None)] if m is not None
            ]
        head = getattr(model, "head", None)
        if head is not None:
            for name, attr in (
                ("feature DPT", "feature_dpt"),
                ("sparse U-Net", "unet"),
                ("decoder", "decoder"),
            ):
                if getattr(head, attr, None) is not None:
                    g[name] = [getattr(head, attr)]
            g["_head"] = [head]
        dev = next(iter(model.parameters())).device if any(True for _ in model.parameters()) else None
        return ModuleTimer({k: v for k, v in g.items() if v}, cuda=dev is not None and dev.type == "cuda")

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    def _pre(self, mod, args) -> None:
        self._starts.setdefault(id(mod), []).append(self._now())

    def _post_for(self, name: str):
        def post(mod, args, out) -> None:
            st = self._starts.get(id(mod))
            if st:
                self.times[name] = self.times.get(name, 0.0) + self._now() - st.pop()

        return post

    @contextmanager
    def active(self) -> Iterator[ModuleTimer]:
        handles = []
        for name, mods in self.groups.items():
            post = self._post_for(name)
            for m in mods:
                handles.append(m.register_forward_pre_hook(self._pre))
                handles.append(m.register_forward_hook(post))
        try:
            yield self
        finally:
            for h in handles:
                h.remove()
            self._starts.clear()

    def take(self) -> dict[str, float]:
        t, self.times = self.times, {}
        return t


def runtime_breakdown(
    modules: dict[str, float], reconstruct_s: float, render_s: float, uses_tto: bool
) -> dict[str, float]:
    """Chart entries from the module timer, the reconstruction and the render times: the head's
    own time minus its sub-modules is "lift + voxelize"; what the modules do not cover of the
    reconstruction is "TTO (LoRA steps, alignment)" with TTO, "other" without."""
    m = dict(modules)
    head = m.pop("_head", None)
    out = {k: v for k, v in m.items()}
    if head is not None:
        out["lift + voxelize"] = max(
            head - sum(m.get(k, 0.0) for k in ("feature DPT", "sparse U-Net", "decoder")), 0.0
        )
    covered = sum(m.values()) + (
        head - sum(m.get(k, 0.0) for k in ("feature DPT", "sparse U-Net", "decoder"))
        if head is not None
        else 0.0
    )
    out["TTO (LoRA steps, alignment)" if uses_tto else "other"] = max(reconstruct_s - covered, 0.0)
    out["render"] = render_s
    return out


# ------------------------------------------------------------------------------------------------
# scenes
# ------------------------------------------------------------------------------------------------
@dataclass
class _Sized:
    """What :func:`pipeline.fit_views` reads of a backend: its longest side and patch size."""

    process_res: int | None
    patch_size: int | None


def load_scene(
    reader, dataset: str, scene: str, sel: FrameSelection, seed: int, backend=None,
    long_side: int | None = None,
) -> tuple[Views, Views | None, dict]:
    """(context views, test views or None, split record) at the backend's input size, or at a
    longest side of ``long_side`` (with the backend's patch size) when given."""
    n = reader.num_frames(scene)
    split = select_frames(n, sel, dataset=dataset, scene=scene, seed=seed)
    idx = split.context + split.test
    views = reader.load(scene, idx, load_depth=bool(getattr(reader, "has_depth", False)))
    if backend is not None:
        sized = backend if long_side is None else _Sized(int(long_side), getattr(backend, "patch_size", 14))
        views, _ = pipeline.fit_views(views, sized)  # the preset's size (or long_side), aspect kept
    k = len(split.context)
    ctx = views.select(list(range(k)))
    test = views.select(list(range(k, len(idx)))) if split.test else None
    names = list(views.names)
    record = {
        "frames": n,
        "context": split.context,
        "test": split.test,
        "context_names": names[:k],
        "test_names": names[k:],
        "size": [views.height, views.width],
    }
    return ctx, test, record


def _strip(res: dict) -> dict:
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


def _sweep_csv(sweep: dict) -> str:
    lines = ["iterations,protocol,lpips,abs_rel,psnr"]
    for j, k in enumerate(sweep["iterations"]):
        cells = [
            ("" if sweep[key][j] is None else repr(float(sweep[key][j])))
            for key in ("lpips", "abs_rel", "psnr")
        ]
        lines.append(f"{k},{sweep['protocol']}," + ",".join(cells))
    return "\n".join(lines) + "\n"


def _depth_note(settings: list[Setting], depth_scale: str, unit: str, align: str = "umeyama") -> str:
    parts = []
    if any(s.uses_tto for s in settings):
        parts.append("TTO settings: none (TTO puts the scene in the given cameras' units)")
    for s in settings:
        if s.camera_enc:
            parts.append(f"{s.name}: none (the head lifts with the given cameras)")
    for s in settings:
        if s.uses_tto or s.camera_enc:
            continue
        if depth_scale == "median":
            how = "median scaling, median(gt) / median(pred) over all views of the protocol"
        elif align == "first_camera":
            how = ("the first-camera alignment's scale (the given over the predicted mean camera-centre "
                   "distance in the first camera's frame)")
        else:
            how = "Umeyama Sim(3) scale of the predicted to the given context camera centres"
        parts.append(f"{s.name}: {how}")
        break
    return "; ".join(parts) + f". Depth metrics on valid ground-truth pixels; RMSE in {unit}."


def _surface_note(status: dict[str, dict], cfg, eval_root, failures: list[str] = ()) -> str:
    """How the DTU Chamfer was computed, and which scenes (or rows) have none and why."""
    cfg = cfg or SurfaceConfig()
    bad = {s: d["reason"] for s, d in status.items() if not d.get("available")}
    if status and len(bad) == len(status) and len(set(bad.values())) == 1:
        return f"unavailable ({next(iter(bad.values()))}); shown as n/a, never as 0."
    text = (
        f"official protocol ({cfg.downsample:g} mm thinning, ObsMask, ground plane, "
        f"{cfg.max_dist:g} mm cap) on the rendered depth of each protocol's views fused into one "
        f"cloud (pixels with alpha >= {cfg.min_alpha:g}"
        + (", object masks applied when the dataset has them" if cfg.use_masks else "")
        + f"), mapped to DTU world mm; evaluation data: {eval_root}."
    )
    if bad or failures:
        text += " n/a for " + "; ".join([f"{s}: {r}" for s, r in bad.items()] + list(failures)) + "."
    return text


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
    timer: ModuleTimer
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
    files, notes = _write_tables(run, res, out)
    summary = {
        "options": {k: v for k, v in dataclasses.asdict(opts).items() if k != "progress"},
        "settings": [dataclasses.asdict(s) for s in run.settings],
        "frame_selection": run.sel.to_dict(),
        "protocol": {
            **run.cfg.to_dict(),
            "name": opts.protocol,
            "process_res": effective_process_res(opts),
            "model_overrides": model_overrides_for(opts),
            "pose_alignment": notes["align"],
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
            "note": notes["surface"],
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
                         no_tto_align="first_camera" if opts.protocol == "paper" else "umeyama")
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
                              + "; build it with eval.runner.model_overrides_for(opts)", param="protocol")
    lpips_net, lpips_reason = load_lpips(opts.lpips, opts.lpips_weights, opts.device or "cpu")
    model = getattr(backend, "model", None)  # module timings need the real model; fakes have none
    timer = ModuleTimer.for_model(model) if model is not None else ModuleTimer({})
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
            one["settings"].append(_strip(r))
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


def _write_tables(run: _Run, res: _Results, out: Path) -> tuple[dict[str, str], dict[str, str | None]]:
    """per_scene.csv, aggregate.csv/json, runtime.json, the sweep, the figures and tables.md.
    Returns ({what: file}, {"depth": note, "surface": note, "align": note})."""
    opts, unit = run.opts, run.unit
    agg = tables.aggregate_rows(res.rows)
    files = {
        "per_scene_csv": "per_scene.csv",
        "aggregate_csv": "aggregate.csv",
        "aggregate_json": "aggregate.json",
        "tables": "tables.md",
        "runtime": "runtime.json",
        "scenes": "scenes",
    }
    tables.write_csv(out / "per_scene.csv", res.rows)
    tables.write_csv(out / "aggregate.csv", agg)
    short_reason = None if run.lpips_reason is None else run.lpips_reason.splitlines()[0]
    if getattr(run.reader, "has_depth", False):
        depth_note = _depth_note(run.settings, opts.depth_scale, unit, run.cfg.no_tto_align)
    elif opts.dataset == "tanks_temples":
        depth_note = TNT_DEPTH_NOTE
    else:
        depth_note = f"{opts.dataset} has no ground-truth depth: RGB metrics only."
    align_note = PAPER_ALIGN_NOTE if run.cfg.no_tto_align == "first_camera" else DEFAULT_ALIGN_NOTE
    surface_note = (
        _surface_note(res.surface_status, run.surface_cfg, run.surface_root, res.surface_failures)
        if run.surface_cfg is not None
        else None
    )
    tables.write_json(out / "aggregate.json", {
        "rows": agg,
        "dataset": opts.dataset,
        "depth_unit": unit,
        "depth_scale_note": depth_note,
        "lpips_unavailable": short_reason,
        "surface_note": surface_note,
    })
    sizes = sorted({tuple(r["split"]["size"]) for r in res.scene_results})
    res_px = effective_process_res(opts) or getattr(run.backend, "process_res", None)
    runtime = {"seconds_per_scene": res.runtime, "device": opts.device, "scenes": len(res.scene_results),
               "process_res": res_px, "sizes": [list(x) for x in sizes]}
    tables.write_json(out / "runtime.json", runtime)
    sweep = None
    if opts.sweep:
        sweep = tto_sweep(run.backend, res.loaded, list(opts.sweep), run.cfg, lpips_net=run.lpips_net,
                          lpips_reason=run.lpips_reason,
                          zero=WITHOUT_TTO if opts.protocol == "paper" else "tto@0")
        tables.write_json(out / "sweep.json", sweep)
        atomic_write_text(out / "sweep.csv", _sweep_csv(sweep))
        files.update(sweep_json="sweep.json", sweep_csv="sweep.csv")
    if opts.figures:
        plot_runtime(res.runtime, out / "figures" / "runtime.png",
                     title=f"{opts.method} on {opts.dataset}: seconds per module ({opts.device})")
        files["runtime_figure"] = "figures/runtime.png"
        if sweep is not None:
            plot_tto_sweep(sweep, out / "figures" / "tto_sweep.png", title=f"{opts.method} on {opts.dataset}")
            files["sweep_figure"] = "figures/tto_sweep.png"
    sel = run.sel
    notes = [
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
    md = tables.markdown_tables(agg, title=f"{opts.method} on {opts.dataset}", depth_unit=unit,
                                depth_scale_note=depth_note, lpips_note=short_reason, per_scene=res.rows,
                                notes=notes, surface_note=surface_note)
    atomic_write_text(out / "tables.md", md)
    return files, {"depth": depth_note, "surface": surface_note, "align": align_note}
