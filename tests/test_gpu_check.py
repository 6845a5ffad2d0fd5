"""scripts/gpu_check.py --dry-run-cpu: every check's code path on the CPU, one Markdown report.

The dry run tests the script (Triton under its interpreter, spconv's CPU kernels, the VFM float32
against itself, the benches at tiny sizes), not a GPU.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.py"


def test_shell_wrapper_parses():
    subprocess.run(["bash", "-n", str(ROOT / "scripts" / "gpu_check.sh")], check=True)


@pytest.mark.slow
def test_dry_run_writes_one_table_with_every_section_and_passes(tmp_path):
    pytest.importorskip("triton")
    out, copy_dir = tmp_path / "report.md", tmp_path / "outdir"
    env = dict(os.environ, OUT=str(copy_dir))
    env.pop("TRITON_INTERPRET", None)  # the script sets it itself, before importing triton
    p = subprocess.run([sys.executable, str(SCRIPT), "--dry-run-cpu", "--out", str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=170)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    text = out.read_text()
    assert (copy_dir / "report.md").read_text() == text
    assert text in p.stdout
    lines = text.strip().splitlines()
    assert lines[-1] == "GPU CHECK: PASS"
    assert text.count("| section | check | result | status |") == 1  # one table
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| section")]
    sections = {line.split("|")[1].strip() for line in rows}
    assert {"device", "render", "sparse", "vfm", "timing"} <= sections, sections
    for section in ("render", "vfm"):
        assert any(line.split("|")[1].strip() == section and line.rstrip().endswith("| PASS |")
                   for line in rows), section
    for want in ("R fwd triton vs torch", "R grads triton vs torch", "V median fwd triton vs torch",
                 "V median grads triton vs torch", "depth, fp32 vs fp32", "bench/render.py",
                 "bench/head.py", "bench/vfm.py", "bench/tto.py"):
        assert want in text, want
    assert "| FAIL |" not in text and "**ERROR**" not in text and "**FAIL**" not in text
    sparse = [line for line in rows if line.split("|")[1].strip() == "sparse"]
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        assert any("SKIP" in line for line in sparse)
    else:
        assert sum(line.rstrip().endswith("| PASS |") for line in sparse) == 4


def test_no_cuda_exits_2_with_a_message():
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    p = subprocess.run([sys.executable, str(SCRIPT), "--skip-bench"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2
    assert "--dry-run-cpu" in p.stderr
