"""Stills of the viewer through headless Chromium (Debian's ``chromium`` package), driven over the
DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON messages ending in a NUL byte, on
file descriptors 3 (to Chromium) and 4 (from it)); no websocket library and no Node needed.

The viewer draws asynchronously (Spark parses the scene and sorts its splats in web workers), so a
still is taken only once the page says it has drawn (``document.body.dataset.ready``) or has
failed (``dataset.error``), not after a fixed time. SwiftShader supplies WebGL without a GPU.
Used by ``voxeltto view --screenshot`` and by the viewer tests.
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from voxeltto.core.errors import InputNotFoundError, VoxelTTOError

__all__ = ["find_chromium", "screenshot"]

INSTALL_HINT = "install it with `apt-get install -y chromium` (Debian) or set VOXELTTO_CHROMIUM"

READY = "document.body && (document.body.dataset.error ? 'error: ' + document.body.dataset.error : " \
        "document.body.dataset.ready === '1' ? 'ready' : '')"


class ViewerError(VoxelTTOError):
    """The viewer page reported an error, or did not draw in time."""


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


class _Pipe:
    """The DevTools protocol over Chromium's pipe: one request at a time, events skipped."""

    def __init__(self, proc: subprocess.Popen, to_chrome: int, from_chrome: int):
        self.proc, self.w, self.r = proc, to_chrome, from_chrome
        self.buf = b""
        self.next_id = 0

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             deadline: float | None = None) -> dict[str, Any]:
        self.next_id += 1
        msg: dict[str, Any] = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise ViewerError(f"chromium: {method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    def _read(self, deadline: float | None) -> dict[str, Any]:
        while b"\0" not in self.buf:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise TimeoutError
            ready, _, _ = select.select([self.r], [], [], left)
            if not ready:
                raise TimeoutError
            chunk = os.read(self.r, 1 << 20)
            if not chunk:
                raise ViewerError(f"chromium exited (code {self.proc.poll()})")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)


def screenshot(url: str, out_png: str | Path, *, width: int = 320, height: int = 240,
               timeout_s: float = 120.0, steps: Sequence[str] = ()) -> Path:
    """Load ``url`` headless at ``width`` x ``height``, wait until the viewer has drawn, run each
    JavaScript snippet of ``steps`` in turn (each followed by the same wait: a step that changes
    the view sets ``dataset.ready`` back to ``""`` itself or through the viewer's hooks), and
    write the final frame to ``out_png``. Raises :class:`ViewerError` with the page's own message
    when it reports one, or when it has not drawn within ``timeout_s``."""
    exe = find_chromium()
    if exe is None:
        raise InputNotFoundError(f"no Chromium found; {INSTALL_HINT}")
    out_png = Path(out_png)
    deadline = time.monotonic() + timeout_s
    to_r, to_w = os.pipe()  # we write commands to to_w; chromium reads fd 3
    from_r, from_w = os.pipe()  # chromium writes fd 4; we read from_r
    with tempfile.TemporaryDirectory(prefix="voxeltto-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader",
               "--enable-unsafe-swiftshader", "--disable-background-networking", "--no-first-run",
               "--disable-component-update", "--disable-sync", "--hide-scrollbars", "--mute-audio",
               f"--user-data-dir={profile}", f"--window-size={width},{height}",
               "--remote-debugging-pipe", "about:blank"]

        def fds():  # in the child: the pipe ends on 3 and 4, as --remote-debugging-pipe expects
            a, b = os.dup(to_r), os.dup(from_w)  # first out of the way of 3 and 4
            os.dup2(a, 3)  # dup2 leaves the copies inheritable; every other descriptor is not
            os.dup2(b, 4)

        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, preexec_fn=fds, close_fds=False)
        os.close(to_r)
        os.close(from_w)
        cdp = _Pipe(proc, to_w, from_r)
        try:
            png = _capture(cdp, url, width, height, steps, deadline)
        except TimeoutError:
            raise ViewerError(f"the viewer did not draw within {timeout_s:.0f} s ({url})") from None
        finally:
            try:
                cdp.call("Browser.close", deadline=time.monotonic() + 5)
            except (OSError, TimeoutError, ViewerError):
                pass
            os.close(to_w)
            os.close(from_r)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    tmp = out_png.with_name(f".{out_png.name}.tmp-{os.getpid()}")
    tmp.write_bytes(png)
    os.replace(tmp, out_png)
    return out_png


def _capture(cdp: _Pipe, url: str, width: int, height: int, steps: Sequence[str], deadline: float) -> bytes:
    targets = cdp.call("Target.getTargets", deadline=deadline)["targetInfos"]
    page = next(t["targetId"] for t in targets if t["type"] == "page")
    session = cdp.call("Target.attachToTarget", {"targetId": page, "flatten": True},
                       deadline=deadline)["sessionId"]
    cdp.call("Emulation.setDeviceMetricsOverride",
             {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session, deadline)
    cdp.call("Page.navigate", {"url": url}, session, deadline)

    def wait() -> None:
        while True:
            r = cdp.call("Runtime.evaluate", {"expression": READY, "returnByValue": True}, session, deadline)
            state = r.get("result", {}).get("value") or ""
            if state == "ready":
                return
            if state.startswith("error: "):
                raise ViewerError(f"the viewer page reports {state}")
            time.sleep(0.1)

    wait()
    for js in steps:
        cdp.call("Runtime.evaluate", {"expression": js, "awaitPromise": True}, session, deadline)
        wait()
    shot = cdp.call("Page.captureScreenshot", {"format": "png"}, session, deadline)
    return base64.b64decode(shot["data"])
