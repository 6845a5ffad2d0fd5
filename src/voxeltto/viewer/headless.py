"""Screenshots of the viewer through headless Chromium (Debian's ``chromium`` package).

Used by the viewer test and by anyone wanting a still of a scene without a display. SwiftShader
supplies WebGL without a GPU.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from voxeltto.core.errors import InputNotFoundError

__all__ = ["find_chromium", "screenshot"]

INSTALL_HINT = "install it with `apt-get install -y chromium` (Debian) or set VOXELTTO_CHROMIUM"


def find_chromium() -> str | None:
    """Path of a Chromium binary: $VOXELTTO_CHROMIUM, else chromium / chromium-browser / google-chrome."""
    env = os.environ.get("VOXELTTO_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def screenshot(url: str, out_png: str | Path, *, width: int = 320, height: int = 240,
               budget_ms: int = 5000, timeout_s: float = 120.0) -> Path:
    """Load ``url`` headless and write a ``width`` x ``height`` PNG to ``out_png``."""
    exe = find_chromium()
    if exe is None:
        raise InputNotFoundError(f"no Chromium found; {INSTALL_HINT}")
    out_png = Path(out_png)
    with tempfile.TemporaryDirectory(prefix="voxeltto-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader",
               "--enable-unsafe-swiftshader", "--disable-background-networking", "--no-first-run",
               "--disable-component-update", "--disable-sync", "--hide-scrollbars",
               f"--user-data-dir={profile}", f"--window-size={width},{height}",
               f"--virtual-time-budget={budget_ms}", f"--screenshot={out_png}", url]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if r.returncode != 0 or not out_png.is_file():
        raise RuntimeError(f"chromium failed (exit {r.returncode}): {r.stderr[-1500:]}")
    return out_png
