"""``voxeltto view``: the scene in a browser, drawn by Spark (vendored; :mod:`voxeltto.viewer`)."""

from __future__ import annotations

import argparse
import time

EXAMPLES = """examples:
  voxeltto view --scene out/                   # prints the URL and opens the default browser
  voxeltto view --scene out/ --port 8080 --no-browser
  voxeltto view --scene out/ --html out/viewer.html      # one offline file (scene inside as SPZ)
  voxeltto view --scene out/ --html v.html --embed ply   # ... with the scene's PLY, lossless
  voxeltto view --scene out/ --screenshot still.png      # headless Chromium still (needs chromium)
"""


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("view", help="view a scene in the browser (Spark splat renderer, SH colour)",
                       description="Serve a viewer of the scene on localhost: the scene's own PLY drawn "
                                   "by Spark (three.js), view-dependent colour included (drag to orbit, "
                                   "shift-drag to pan, wheel to zoom, r to reset to the first input "
                                   "camera).",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, metavar="DIR", help="a reconstruct --out folder")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=0, help="port 1..65535 (default 0: any free one)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser")
    p.add_argument("--html", metavar="FILE", help="write a self-contained viewer page instead of serving")
    p.add_argument("--embed", choices=("spz", "ply"), default="spz",
                   help="the scene file inside --html: spz (about 1/10 of the PLY, >= 40 dB) or ply "
                        "(lossless; default spz)")
    p.add_argument("--screenshot", metavar="PNG", help="save a headless-Chromium still and exit")
    p.add_argument("--size", default="960x640",
                   help="screenshot size WxH, at least 320x200 (default 960x640)")
    return p


def run(args: argparse.Namespace) -> int:
    from voxeltto.core.errors import InputError
    from voxeltto.io.outdir import check_output_file
    from voxeltto.pipeline import check_scene_dir, load_scene
    from voxeltto.viewer import make_server, screenshot, serve_in_thread, write_static_viewer

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must be between 0 and 65535 (0: any free port), got {args.port}")
    scene = check_scene_dir(args.scene)
    inputs = [scene / "scene.ply", scene / "cameras.json"]
    if args.html:
        check_output_file(args.html, inputs=inputs, what="--html", suffixes=(".html",))
    if args.screenshot:
        check_output_file(args.screenshot, inputs=inputs, what="--screenshot", suffixes=(".png",))
    g, cams, _ = load_scene(scene)
    if args.html:
        print(f"wrote {write_static_viewer(args.html, g, cams, fmt=args.embed)}")
        return 0
    ply_bytes = (scene / "scene.ply").read_bytes()  # served as it is: the scene's own file
    if args.screenshot:
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            raise InputError(f"--size must look like 960x640, got {args.size!r}") from None
        if w < 320 or h < 200:
            # headless Chromium clamps smaller windows and the still comes out empty
            raise InputError(f"--size {args.size} is too small for a headless still; use at least 320x200")
        srv, url = serve_in_thread(g, cams, host=args.host, port=args.port, data=ply_bytes)
        try:
            print(f"wrote {screenshot(url, args.screenshot, width=w, height=h)}")
        finally:
            srv.shutdown()
            srv.server_close()
        return 0
    try:
        srv = make_server(g, cams, host=args.host, port=args.port, data=ply_bytes)
    except OSError as e:  # port taken, privileged, or an address this machine does not have
        raise InputError(f"cannot serve on {args.host}:{args.port}: {e.strerror or e}; pass another --port "
                         "(or none: any free one) or --host") from None
    host, port = srv.server_address[:2]
    url = f"http://{host}:{port}/"
    print(f"serving {len(g)} Gaussians at {url} (Ctrl-C to stop)", flush=True)
    if not args.no_browser:
        import threading
        import webbrowser

        threading.Timer(0.5, lambda: webbrowser.open(url)).start()
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        time.sleep(0)
    finally:
        srv.server_close()
    return 0
