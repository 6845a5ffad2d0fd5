"""The import-layer contract of ``src/voxeltto`` (README, Layout), and the CLI held to the options.

Layers, lowest first; a module may import its own layer and any layer below, never one above. Every
import counts, at module level or inside a function (a function-local import cannot dodge the
contract). The root package (``voxeltto.__version__``) is below everything.
"""

from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

# lowest first; modules of one layer may import each other
LAYERS: list[tuple[str, ...]] = [
    ("core",),
    ("io",),
    ("metrics",),
    ("data",),
    ("render", "vfm"),
    ("head",),
    ("tto",),
    ("model", "build"),
    ("refine",),
    ("report", "viewer"),
    ("pipeline",),
    ("train",),
    ("eval",),
    ("cli",),
]
# entry points that are commands, whatever package they sit in
MODULE_LAYER = {"voxeltto.train.__main__": "cli"}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, imported module) of every import in the file, relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # "from voxeltto import pipeline": the name may be a module
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names]
    return out


def layer_of(module: str, package: str, layers: list[tuple[str, ...]],
             overrides: dict[str, str]) -> int | None:
    """Index of ``module``'s layer; None for the root package itself, -1 for a module of an
    unknown sub-package (itself a violation: every module belongs to a layer)."""
    for name, layer in overrides.items():
        if module == name or module.startswith(name + "."):
            return next(i for i, names in enumerate(layers) if layer in names)
    parts = module.split(".")
    if parts[0] != package or len(parts) == 1 or parts[1] in ("__version__", "__main__"):
        return None
    return next((i for i, names in enumerate(layers) if parts[1] in names), -1)


def violations(root: Path, package: str = "voxeltto", layers: list[tuple[str, ...]] = LAYERS,
               overrides: dict[str, str] | None = None) -> list[str]:
    """Every import under ``root/package`` that goes to a higher layer, as "file:line: a -> b"."""
    overrides = MODULE_LAYER if overrides is None else overrides
    found = []
    for path in sorted((root / package).rglob("*.py")):
        module = _module_name(path, root)
        own = layer_of(module, package, layers, overrides)
        if own == -1:
            found.append(f"{path.relative_to(root)}: module {module} belongs to no layer")
            continue
        for line, target in _imports(path, module):
            if not target.startswith(package + "."):
                continue
            to = layer_of(target, package, layers, overrides)
            if own is not None and to is not None and to > own:
                found.append(f"{path.relative_to(root)}:{line}: {module} -> {target}")
    return found


def test_source_tree_keeps_the_layers():
    bad = violations(SRC)
    assert not bad, "upward imports (README, Layout):\n" + "\n".join(bad)


# a package whose layers above may use only its public entry points: the names of its __all__,
# imported from the package itself (not from its modules)
PUBLIC_ONLY = {"pipeline": ["tto"]}


def _public_names(root: Path, package: str, target: str) -> set[str]:
    tree = ast.parse((root / package / target / "__init__.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return {ast.literal_eval(e) for e in node.value.elts}
    return set()


def private_imports(root: Path, package: str = "voxeltto",
                    public_only: dict[str, list[str]] = PUBLIC_ONLY) -> list[str]:
    """Every import by a module of ``importer`` of ``target``'s modules, or of a name that is not in
    ``target``'s ``__all__``, as "file:line: a -> b"."""
    found = []
    for importer, targets in public_only.items():
        for path in sorted((root / package / importer).rglob("*.py")):
            module = _module_name(path, root)
            for target in targets:
                base = f"{package}.{target}"
                public = _public_names(root, package, target)
                for line, name in _imports(path, module):
                    if not name.startswith(base + "."):
                        continue
                    rest = name[len(base) + 1:]
                    if "." in rest or rest not in public:
                        found.append(f"{path.relative_to(root)}:{line}: {module} -> {name}")
    return found


def test_pipeline_uses_only_the_public_entry_points_of_tto():
    bad = private_imports(SRC)
    assert not bad, "imports past voxeltto.tto's __all__:\n" + "\n".join(bad)


def _scratch(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / "voxeltto" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return tmp_path


def test_checker_finds_an_upward_import(tmp_path):
    root = _scratch(tmp_path, {
        "__init__.py": "__version__ = '0'\n",
        "core/__init__.py": "",
        "core/a.py": "from voxeltto import __version__\n",  # the root package: allowed
        "io/__init__.py": "",
        "io/b.py": "from voxeltto.core.a import x\n",  # downward: fine
        "render/__init__.py": "",
        # upward, hidden in a function
        "render/c.py": "def f():\n    from voxeltto.pipeline.run import reconstruct\n",
        "cli/__init__.py": "",
        "cli/d.py": "from ..core import a\nfrom voxeltto import pipeline\n",  # relative down, root-level name
        "pipeline/__init__.py": "from ..cli import d\n",  # relative upward
    })
    bad = violations(root)
    assert bad == ["voxeltto/pipeline/__init__.py:1: voxeltto.pipeline -> voxeltto.cli.d",
                   "voxeltto/render/c.py:2: voxeltto.render.c -> voxeltto.pipeline.run.reconstruct"], bad


def test_public_entry_check_finds_a_private_import(tmp_path):
    root = _scratch(tmp_path, {
        "__init__.py": "",
        "tto/__init__.py": "from .loop import run_tto\n__all__ = ['run_tto']\n",
        "tto/loop.py": "def run_tto(): ...\ndef _inner(): ...\n",
        "pipeline/__init__.py": "",
        "pipeline/a.py": "from voxeltto.tto import run_tto\n",  # public: fine
        "pipeline/b.py": "from voxeltto.tto.loop import run_tto\n",  # a module of tto
        "pipeline/c.py": "def f():\n    from ..tto import _inner\n",  # not in __all__
    })
    assert private_imports(root) == [
        "voxeltto/pipeline/b.py:1: voxeltto.pipeline.b -> voxeltto.tto.loop.run_tto",
        "voxeltto/pipeline/c.py:2: voxeltto.pipeline.c -> voxeltto.tto._inner"]


def test_checker_flags_a_package_outside_every_layer(tmp_path):
    root = _scratch(tmp_path, {"__init__.py": "", "extras/__init__.py": "import os\n"})
    assert violations(root) == ["voxeltto/extras/__init__.py: module voxeltto.extras belongs to no layer"]


def test_checker_honours_entry_point_overrides(tmp_path):
    files = {"__init__.py": "", "train/__init__.py": "", "cli/__init__.py": "",
             "train/__main__.py": "from voxeltto.cli import main\n"}
    root = _scratch(tmp_path, files)
    assert violations(root, overrides={}) == ["voxeltto/train/__main__.py:1: voxeltto.train.__main__ -> "
                                              "voxeltto.cli.main"]
    assert violations(root) == []


# ------------------------------------------------------------------------------------------------
# the CLI's flags are the library's options
# ------------------------------------------------------------------------------------------------
def _subparser(name: str):
    from voxeltto.cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices[name]


CLI_ONLY = {"reconstruct": {"images", "video", "fps", "frames", "masks", "mask_color", "cameras",
                            "skip_unmatched", "no_report", "out", "help"}}
# flags whose values the CLI spells differently from the option
SPELLED = {"depth_refine": {"auto": None, "on": True, "off": False}}


def test_reconstruct_flags_match_reconstruct_options():
    from voxeltto.cli.flags import options_from_args
    from voxeltto.cli.reconstruct import RECONSTRUCT_FLAGS
    from voxeltto.pipeline import ReconstructOptions

    parser = _subparser("reconstruct")
    actions = {a.dest: a for a in parser._actions}
    hints = typing.get_type_hints(ReconstructOptions)
    for f in dataclasses.fields(ReconstructOptions):
        assert f.name in actions, f"ReconstructOptions.{f.name} has no flag"
        a = actions[f.name]
        assert a.help, f"--{f.name}: no help (the field has no docstring)"
        if f.name in SPELLED:
            assert SPELLED[f.name][a.default] == f.default
            assert set(a.choices) == set(SPELLED[f.name])
            continue
        assert a.default == f.default, f"--{f.name}: default {a.default!r} vs option {f.default!r}"
        if typing.get_origin(hints[f.name]) is typing.Literal:
            assert tuple(a.choices) == typing.get_args(hints[f.name]), f.name
    assert actions["progress"].option_strings == ["--quiet"] and actions["tto_steps"].option_strings == [
        "--tto-steps"]
    extra = set(actions) - {f.name for f in dataclasses.fields(ReconstructOptions)} - CLI_ONLY["reconstruct"]
    assert not extra, f"flags without an option: {extra}"
    # the flags' values come back as the options: defaults, and every kind of flag set
    base = ["--images", "x", "--out", "o"]
    default = options_from_args(ReconstructOptions, parser.parse_args(base), RECONSTRUCT_FLAGS)
    assert default == ReconstructOptions()
    args = parser.parse_args(base + ["--tto-steps", "7", "--depth-refine", "off", "--quiet", "--route",
                                     "paper", "--window", "0", "--keep-partial"])
    assert options_from_args(ReconstructOptions, args, RECONSTRUCT_FLAGS) == ReconstructOptions(
        tto_steps=7, depth_refine=False, progress=False, route="paper", window=0, keep_partial=True)


@pytest.mark.parametrize("command", ["reconstruct", "render", "demo", "eval"])
def test_renderer_flags_come_from_render_modes(command):
    from voxeltto.render import RENDER_MODES

    actions = {a.dest: a for a in _subparser(command)._actions}
    assert tuple(actions["renderer"].choices) == RENDER_MODES


def test_export_choices_come_from_the_registry():
    from voxeltto.io.exports import EXPORT_FORMATS

    actions = {a.dest: a for a in _subparser("export")._actions}
    assert tuple(actions["format"].choices) == tuple(EXPORT_FORMATS)


# EvalOptions fields set through the dataset / protocol configs, not flags; flags of eval alone
NOT_FLAGS = {"dataset_kwargs", "surface"}
EVAL_CLI_ONLY = {"help", "out", "ablation", "train_config", "train_override", "voxel_sizes", "combine",
                 "paper_tables"}


def test_eval_flags_match_eval_options():
    from voxeltto.cli.eval_cmd import EVAL_FLAGS
    from voxeltto.cli.flags import options_from_args
    from voxeltto.eval.options import EvalOptions

    parser = _subparser("eval")
    actions = {a.dest: a for a in parser._actions}
    hints = typing.get_type_hints(EvalOptions)
    for f in dataclasses.fields(EvalOptions):
        if f.name in NOT_FLAGS:
            assert f.name not in actions
            continue
        assert f.name in actions, f"EvalOptions.{f.name} has no flag"
        a = actions[f.name]
        assert a.help, f"--{f.name}: no help (the field has no docstring)"
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory() \
            if f.default_factory is not dataclasses.MISSING else None
        if f.name not in ("dataset", "root"):  # required unless --combine: no default on either side
            assert a.default == default, f"{a.option_strings}: default {a.default!r} vs option {default!r}"
        if typing.get_origin(hints[f.name]) is typing.Literal:
            assert tuple(a.choices) == typing.get_args(hints[f.name]), f.name
    spelled = {d: actions[d].option_strings for d in ("n_context", "model_overrides", "lpips", "progress")}
    assert spelled == {"n_context": ["--context-views"], "model_overrides": ["--override"],
                       "lpips": ["--no-lpips"], "progress": ["--quiet"]}
    extra = set(actions) - {f.name for f in dataclasses.fields(EvalOptions)} - EVAL_CLI_ONLY
    assert not extra, f"flags without an option: {extra}"
    args = parser.parse_args(["--dataset", "dtu", "--root", "r", "--out", "o", "--override", "a=1",
                              "--override", "b=2", "--no-lpips", "--sweep", "0,5", "--context-views", "3",
                              "--quiet"])
    got = options_from_args(EvalOptions, args, EVAL_FLAGS)
    assert got == EvalOptions(dataset="dtu", root="r", model_overrides=["a=1", "b=2"], lpips=False,
                              sweep=[0, 5], n_context=3, progress=False)


def test_refine_flags_cover_refine_config_and_override_the_config_file():
    from voxeltto.cli.flags import given_options
    from voxeltto.cli.refine_cmd import REFINE_FLAGS
    from voxeltto.refine import RefineConfig

    parser = _subparser("refine")
    actions = {a.dest: a for a in parser._actions}
    for f in dataclasses.fields(RefineConfig):
        assert f.name in actions and actions[f.name].help, f"RefineConfig.{f.name} has no flag"
    base = ["--scene", "s", "--out", "o"]
    assert given_options(RefineConfig, parser.parse_args(base), REFINE_FLAGS) == {}  # all from the file
    args = parser.parse_args(base + ["--steps", "40", "--no-densify", "--pose-opt", "off", "--lr-shN",
                                     "1e-4"])
    given = given_options(RefineConfig, args, REFINE_FLAGS)
    assert given == {"steps": 40, "densify": False, "pose_opt": False, "lr_shN": 1e-4}
    from_file = RefineConfig(steps=7, ssim_weight=0.5, densify=True)
    assert from_file.replace(**given) == RefineConfig(steps=40, ssim_weight=0.5, densify=False,
                                                      pose_opt=False, lr_shN=1e-4)


def test_options_refuse_bad_values_naming_the_field():
    from voxeltto.core.errors import ConfigError
    from voxeltto.pipeline import ReconstructOptions

    for kw, word in [({"renderer": "X"}, "renderer"), ({"tto_steps": -1}, "tto_steps"),
                     ({"max_views": 0}, "max_views"), ({"device": "tpu"}, "device")]:
        with pytest.raises(ConfigError, match=word):
            ReconstructOptions(**kw).validate()
