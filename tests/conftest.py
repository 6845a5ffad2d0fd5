"""Shared test settings.

Every test runs with one torch intra-op thread: on the 2-core CI machine more threads only contend
(OpenMP spinning made some tests several times slower), and results do not depend on it.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def load_script():
    """``load_script("name")``: the module ``scripts/name.py`` (imported once, kept in sys.modules
    under its name, as dataclasses and pickling of its objects need)."""
    def load(name: str):
        if name not in sys.modules:
            spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[name] = mod
            spec.loader.exec_module(mod)
        return sys.modules[name]

    return load


@pytest.fixture(scope="session")
def fresh_python():
    """``fresh_python(code)``: run ``code`` in a new interpreter (this folder importable, so test
    modules' helpers can be used) and return the last line it printed; fails on a non-zero exit.
    For what one process's state would hide (imports, thread counts)."""
    def run(code: str) -> str:
        pre = f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        p = subprocess.run([sys.executable, "-c", pre + code], capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout.strip().splitlines()[-1]

    return run
