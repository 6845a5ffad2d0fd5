"""HTML report: self-contained (no external fetches), images decode back to the exact pixels,
the TTO curve follows the losses, and the tables carry the numbers."""

from __future__ import annotations

import base64
import io
import re
from html.parser import HTMLParser

import numpy as np
import torch
from PIL import Image

from voxeltto.io.media import to_uint8
from voxeltto.report import build_report, loss_curve_svg, write_report


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.links, self.text = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.srcs.append(a.get("src", ""))
        for k in ("href", "src"):
            if k in a and tag != "img":
                self.links.append(a[k])
        if tag in ("script", "link", "iframe"):
            self.links.append(tag)

    def handle_data(self, data):
        self.text.append(data)


def _decode(src):
    assert src.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1]))).convert("RGB"))


def test_report_is_self_contained_and_exact(tmp_path):
    g = torch.Generator().manual_seed(0)
    inputs = torch.rand(2, 3, 8, 12, generator=g)
    renders = torch.rand(2, 3, 8, 12, generator=g)
    depth = torch.rand(2, 8, 12, generator=g) + 1.0
    depth[0, 0, 0] = 0.0  # invalid pixel -> black
    summary = {"timings_s": {"vfm": 0.25, "head": 0.125},
               "counts": {"views": 2, "voxels": 77, "gaussians": 154},
               "tto": {"steps": 4, "loss": [3.0, 2.0, 1.0, 0.5],
                       "rot_err_deg": {"before": 9.5, "after": 1.25},
                       "trans_err": {"before": 0.4, "after": 0.05}}}
    metrics = {"input views": {"PSNR": 27.125, "SSIM": 0.875}, "test views": {"PSNR": 24.5, "SSIM": 0.8125}}
    path = write_report(tmp_path / "report.html", summary, inputs=inputs, renders=renders, depths=depth,
                        names=["a.png", "b.png"], metrics=metrics)
    text = path.read_text()
    p = _Collect()
    p.feed(text)
    assert p.links == [], f"report references external resources: {p.links}"
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:|//|file:)", text)
    assert len(p.srcs) == 6  # inputs, renders, depth
    for i in range(2):
        np.testing.assert_array_equal(_decode(p.srcs[i]), to_uint8(inputs[i]))
        np.testing.assert_array_equal(_decode(p.srcs[2 + i]), to_uint8(renders[i]))
    d0 = _decode(p.srcs[4])
    assert d0.shape == (8, 12, 3) and (d0[0, 0] == 0).all() and d0[1:].max() > 0
    body = " ".join(p.text)
    for needle in ("27.12", "0.875", "24.5", "9.5", "1.25", "154", "vfm", "0.125", "a.png"):
        assert needle in body, needle


def test_loss_curve_points_follow_values():
    vals = [4.0, 1.0, 2.0, 0.0]
    svg = loss_curve_svg(vals, width=200, height=100, pad=10)
    pts = re.search(r'points="([^"]+)"', svg).group(1).split()
    xy = np.array([[float(v) for v in q.split(",")] for q in pts])
    np.testing.assert_allclose(xy[:, 0], [10, 70, 130, 190])
    # y grows downwards: max loss at the top margin, min at the bottom margin, linear between
    np.testing.assert_allclose(xy[:, 1], 90 - 80 * np.array(vals) / 4.0)


def test_report_without_optional_parts():
    text = build_report({"counts": {"views": 1}})
    assert "<img" not in text and "Counts" in text and "Test-time" not in text


def _tiny_reconstruction(n=2, h=12, w=16, n_gauss=10):
    from voxeltto.core import Cameras, Gaussians, intrinsics_matrix
    from voxeltto.data.views import Views
    from voxeltto.pipeline import Reconstruction

    g = torch.Generator().manual_seed(1)
    K = intrinsics_matrix(*(torch.full((n,), v) for v in (20.0, 20.0, w / 2, h / 2)))
    cams = Cameras(torch.eye(4).expand(n, 4, 4).clone(), K, h, w)
    imgs = torch.rand(n, 3, h, w, generator=g)
    depth = 1 + torch.rand(n, h, w, generator=g)
    gs = Gaussians(torch.randn(n_gauss, 3, generator=g), torch.randn(n_gauss, 4, generator=g),
                   torch.rand(n_gauss, 3, generator=g) * 0.1, torch.rand(n_gauss, generator=g),
                   torch.randn(n_gauss, 1, 3, generator=g))
    views = Views(imgs, cams, None, [f"sub/v{i}.png" for i in range(n)])
    return Reconstruction(views, False, gs, cams, depth, depth + 1, imgs, depth, torch.ones_like(depth),
                          {"timings_s": {}, "counts": {"views": n, "voxels": 5, "gaussians": n_gauss}})


def test_write_reconstruction_layout_and_report_extra(tmp_path):
    from voxeltto.pipeline import write_reconstruction

    rec = _tiny_reconstruction()
    test_gt = torch.rand(1, 3, 12, 16)
    extra = {"test_gt": test_gt, "test_renders": test_gt, "test_names": ["held-out"],
             "metrics": {"test": {"PSNR": 31.5}}}
    files = write_reconstruction(rec, tmp_path, progress=False, report_extra=extra)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [".voxeltto-output.json", "cameras.json", "colmap", "conf", "depth", "renders",
                     "report.html", "scene.ply", "summary.json", "viewer.html"]
    assert sorted(p.name for p in (tmp_path / "depth").iterdir()) == ["sub__v0.npy", "sub__v0.png",
                                                                      "sub__v1.npy", "sub__v1.png"]
    np.testing.assert_array_equal(np.load(tmp_path / "depth" / "sub__v1.npy"), rec.depth[1].numpy())
    text = (tmp_path / "report.html").read_text()
    assert "Test views (rendered)" in text and "held-out" in text and "31.5" in text
    p = _Collect()
    p.feed(text)
    assert len(p.srcs) == 3 * 2 + 2
    # the report's only references: the offline viewer page beside it (a frame and a link)
    assert p.links == ["viewer.html", "iframe", "viewer.html"], p.links
    v = _Collect()
    v.feed((tmp_path / "viewer.html").read_text())
    assert v.links == ["script", "script"] and not v.srcs  # scene and bundle inline: nothing fetched
    assert files["scene"] == str(tmp_path / "scene.ply") and files["viewer"] == str(tmp_path / "viewer.html")


def test_write_reconstruction_failure_leaves_previous_outputs(tmp_path):
    from voxeltto.pipeline import write_reconstruction

    rec = _tiny_reconstruction()
    write_reconstruction(rec, tmp_path, report=False, progress=False)
    before = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    bad = _tiny_reconstruction()
    bad.gaussians.means[3, 1] = float("nan")  # the PLY writer refuses non-finite values
    bad.depth += 5.0
    try:
        write_reconstruction(bad, tmp_path, progress=False)
    except ValueError as e:
        assert "non-finite" in str(e)
    else:
        raise AssertionError("writing NaN Gaussians should fail")
    after = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before  # nothing half-written, nothing replaced, no staging folder left
