"""The real model behind ``voxeltto reconstruct``: weights loading and a tiny end-to-end run.

The weights are random (``--weights random`` or files written here), so nothing about quality is
checked; what is checked is the plumbing between the CLI, :class:`VoxelTTO`, TTO and the
writers: frames, files, counts, the TTO log.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import save_file

import voxeltto.build as build
import voxeltto.pipeline as pipeline
from voxeltto.cli.main import main
from voxeltto.core.errors import VoxelTTOWarning, WeightsError

N, H, W = 3, 28, 42


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    from voxeltto.data import procedural_views
    from voxeltto.io.nerfstudio import write_transforms

    views = procedural_views(7, n_views=N, height=H, width=W, kind="room")
    d = tmp_path_factory.mktemp("photos")
    names = [f"im{i}.png" for i in range(N)]
    for i, n in enumerate(names):
        Image.fromarray((views.images[i].permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)).save(d / n)
    write_transforms(d / "transforms.json", views.cameras, names)
    return d, views


def test_weights_files(tmp_path, capsys):
    from voxeltto.model import VoxelTTO, VoxelTTOConfig

    torch.manual_seed(1)
    m = VoxelTTO(VoxelTTOConfig.preset("tiny"))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.01)
    full = {k: v.contiguous() for k, v in m.state_dict().items()}
    save_file(full, str(tmp_path / "full.safetensors"))
    be = pipeline.load_backend("tiny", str(tmp_path / "full.safetensors"))
    for k, v in be.model.state_dict().items():
        torch.testing.assert_close(v, full[k], rtol=0, atol=0)
    head = {k: v.contiguous() for k, v in m.head.state_dict().items()}
    save_file(head, str(tmp_path / "head.safetensors"))
    with pytest.warns(VoxelTTOWarning, match="no weights for the VFM"):
        be = pipeline.load_backend("tiny", str(tmp_path / "head.safetensors"))
    for k, v in be.model.head.state_dict().items():
        torch.testing.assert_close(v, head[k], rtol=0, atol=0)
    # a training run folder: the latest checkpoint's head weights
    from voxeltto.train.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "run" / "checkpoints", 7, head, {"step": 7}, {"step": 7})
    be = pipeline.load_backend("tiny", str(tmp_path / "run"))
    for k, v in be.model.head.state_dict().items():
        torch.testing.assert_close(v, head[k], rtol=0, atol=0)
    with pytest.raises(WeightsError, match="does not match this preset"):
        pipeline.load_backend("da3-small", str(tmp_path / "full.safetensors"))
    with pytest.raises(FileNotFoundError, match="bundled weights"):
        if build.bundled_weights("da3-base").is_file():
            pytest.skip("da3-base weights are bundled here")
        pipeline.load_backend("da3-base", None)


def test_real_model_unposed_and_posed(photos, tmp_path, capsys):
    d, views = photos
    rc = main(["reconstruct", "--images", str(d), "--preset", "tiny", "--weights", "random",
               "--quiet", "--no-report", "--out", str(tmp_path / "u")])  # the default V renderer
    assert rc == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "u" / "summary.json").read_text())
    assert s["frame"] == "model" and s["backend"] == "voxeltto" and s["counts"]["views"] == N
    assert s["options"]["renderer"] == "V" and np.isfinite(s["metrics"]["input views"]["PSNR"])
    assert s["counts"]["gaussians"] == 2 * s["counts"]["voxels"] > 0
    from voxeltto.io.ply import read_ply

    assert len(read_ply(tmp_path / "u" / "scene.ply")) == s["counts"]["gaussians"]
    rc = main(["reconstruct", "--images", str(d), "--cameras", str(d / "transforms.json"), "--preset", "tiny",
               "--weights", "random", "--tto-steps", "2", "--renderer", "R", "--quiet", "--no-report",
               "--out", str(tmp_path / "p")])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "p" / "summary.json").read_text())
    t = s["tto"]
    assert s["frame"] == "user" and t["steps"] == 2 and len(t["loss"]) == 2
    assert [r["step"] for r in t["log"]] == [0, 1] and [r["loss"] for r in t["log"]] == t["loss"]
    assert all(np.isfinite([t["rot_err_deg"]["before"], t["rot_err_deg"]["after"], t["trans_err"]["after"]]))
    # the output frame is the user's: the first-camera alignment puts predicted view 0 on given view 0
    from voxeltto.io.cameras_json import read_cameras_json

    cams = read_cameras_json(tmp_path / "p" / "cameras.json").cameras
    np.testing.assert_allclose(cams.w2c[0].numpy(), views.cameras.w2c[0].numpy(), atol=1e-4)
    assert np.load(tmp_path / "p" / "depth" / "im1.npy").shape == (H, W)


def test_bundled_tiny_weights_say_what_they_are_for(photos, tmp_path, capsys):
    # issue 17, item 3: a run on the bundled demo weights names the model for real photos; an
    # explicit --weights (here random) does not get the line
    d, _ = photos
    rc = main(["reconstruct", "--images", str(d), "--preset", "tiny", "--quiet", "--no-report",
               "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if "demo model trained on synthetic" in ln]
    assert len(lines) == 1 and "--preset da3-base" in lines[0] and "--weights" in lines[0]
    rc = main(["reconstruct", "--images", str(d), "--preset", "tiny", "--weights", "random", "--quiet",
               "--no-report", "--out", str(tmp_path / "r")])
    assert rc == 0
    assert "demo model trained on synthetic" not in capsys.readouterr().err
