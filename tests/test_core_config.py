"""Config dataclasses: presets, JSON/YAML round trips, overrides, clear errors."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from voxeltto.core.config import Config, ConfigError, register_preset


@dataclass
class _Inner(Config):
    channels: list[int] = field(default_factory=lambda: [8, 16])
    act: str = "gelu"


@dataclass
class _Outer(Config):
    lr: float = 1e-3
    steps: int = 10
    use_bf16: bool = False
    name: str | None = None
    inner: _Inner = field(default_factory=_Inner)
    size: tuple[int, int] = (224, 448)


@register_preset("small")
def _small() -> _Outer:
    return _Outer(steps=3, inner=_Inner(channels=[4]))


def test_round_trips(tmp_path):
    cfg = _Outer(lr=3e-6, name="x", inner=_Inner(channels=[1, 2, 3]), size=(10, 20))
    assert _Outer.from_json(cfg.to_json()) == cfg
    assert _Outer.from_yaml(cfg.to_yaml()) == cfg
    for suffix in (".json", ".yaml"):
        p = tmp_path / f"c{suffix}"
        cfg.save(p)
        assert _Outer.load(p) == cfg


def test_presets():
    assert "small" in _Outer.presets()
    assert _Outer.preset("small").inner.channels == [4]
    with pytest.raises(ConfigError, match="unknown _Outer preset 'big'.*small"):
        _Outer.preset("big")


def test_overrides():
    cfg = _Outer().override(["lr=1e-4", "inner.channels=[2,4]", "use_bf16=true", "name=null"])
    assert cfg.lr == 1e-4 and cfg.inner.channels == [2, 4] and cfg.use_bf16 is True and cfg.name is None
    with pytest.raises(ConfigError, match="no field 'nope'"):
        _Outer().override(["inner.nope=1"])
    with pytest.raises(ConfigError, match="key.sub=value"):
        _Outer().override(["lr"])


def test_bad_values_are_named():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['lrr'\]"):
        _Outer.from_dict({"lrr": 1})
    with pytest.raises(ConfigError, match=r"_Outer.steps: expected an integer"):
        _Outer.from_dict({"steps": "ten"})
    with pytest.raises(ConfigError, match=r"_Outer.inner.channels\[1\]: expected an integer"):
        _Outer.from_dict({"inner": {"channels": [1, "x"]}})
    with pytest.raises(ConfigError, match="expected 2 items"):
        _Outer.from_dict({"size": [1, 2, 3]})


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        _Outer.load(tmp_path / "missing.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("lr: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        _Outer.load(p)


def test_every_config_field_has_a_docstring():
    """Fields are documented one way: a docstring under each field of every Config subclass
    (what the CLI shows as help, voxeltto.core.config.field_docs)."""
    import dataclasses
    import importlib
    import pkgutil

    import voxeltto
    from voxeltto.core.config import Config, field_docs

    for m in pkgutil.walk_packages(voxeltto.__path__, "voxeltto."):
        if "pathtraced" not in m.name and "vendor" not in m.name:
            importlib.import_module(m.name)

    def subclasses(c):
        for s in c.__subclasses__():
            yield s
            yield from subclasses(s)

    missing = []
    for cls in set(subclasses(Config)):
        if not cls.__module__.startswith("voxeltto."):
            continue  # a test's own configs
        docs = field_docs(cls)
        missing += [f"{cls.__module__}.{cls.__name__}.{f.name}" for f in dataclasses.fields(cls)
                    if f.name not in docs]
    assert not missing, "fields without a docstring:\n" + "\n".join(sorted(missing))
