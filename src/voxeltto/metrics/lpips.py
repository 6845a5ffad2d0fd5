"""LPIPS with the VGG16 trunk (Zhang et al. 2018, v0.1), the variant of the feed-forward 3DGS papers.

Written here so no torchvision import is needed. The network is the VGG16 convolutional trunk
(ImageNet weights from torchvision) tapped after relu1_2, relu2_2, relu3_3, relu4_3 and relu5_3;
each tap is unit-normalised over channels, the squared difference is weighted by the LPIPS
"lin" 1x1 heads, averaged over pixels and summed over taps. Inputs in [0, 1] are mapped to
[-1, 1] and through the LPIPS scaling layer first (``normalize=True`` in the ``lpips`` package).

Weights (never unpickled: ``torch.load(weights_only=True)`` or safetensors), looked up in order:

1. the paths passed to :func:`load_lpips_vgg` / :class:`LPIPSVGG.from_files` (``weights`` may be a
   single file holding both parts);
2. ``$VOXELTTO_LPIPS_VGG`` and ``$VOXELTTO_LPIPS_LIN``;
3. torchvision's cache ``<torch.hub.get_dir()>/checkpoints/vgg16-397923af.pth`` for the trunk;
   the installed ``lpips`` package's ``weights/v0.1/vgg.pth`` (found without importing it) or
   ``~/.cache/voxeltto/lpips/vgg.pth`` for the heads.
"""

from __future__ import annotations

import importlib.util
import os
import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils import skip_init

from voxeltto.core.errors import WeightsError
from voxeltto.io.atomic import atomic_path

__all__ = ["LPIPSVGG", "LPIPSWeightsMissing", "load_lpips_vgg", "lpips_vgg", "VGG16_URL", "LPIPS_VGG_LIN_URL",
           "VGG_CHANNELS", "TV_CONV_INDICES"]

VGG16_URL = "https://download.pytorch.org/models/vgg16-397923af.pth"
LPIPS_VGG_LIN_URL = "https://github.com/richzhang/PerceptualSimilarity/raw/master/lpips/weights/v0.1/vgg.pth"

# VGG16 conv widths; "M" is a 2x2 max pool. Index i of torchvision's vgg16().features for each conv.
_VGG_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
TV_CONV_INDICES = [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
# Conv layers after whose ReLU LPIPS takes a feature (relu1_2, relu2_2, relu3_3, relu4_3, relu5_3).
_TAP_AFTER = {1, 3, 6, 9, 12}
VGG_CHANNELS = [64, 128, 256, 512, 512]
# The LPIPS v0.1 scaling layer (ImageNet statistics expressed in [-1, 1] units).
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class LPIPSWeightsMissing(WeightsError):
    """The VGG16 or LPIPS head weights could not be found; the message says what to download."""


def _missing_message(what: str) -> str:
    hub = Path(torch.hub.get_dir()) / "checkpoints"
    return (
        f"LPIPS-VGG weights not found ({what}). It needs two files:\n"
        f"  1. the torchvision VGG16 ImageNet weights: download {VGG16_URL}\n"
        f"     into {hub}/ (torchvision's cache) or pass vgg_weights=PATH / set VOXELTTO_LPIPS_VGG;\n"
        f"  2. the LPIPS v0.1 linear heads: download {LPIPS_VGG_LIN_URL}\n"
        f"     into {Path.home() / '.cache' / 'voxeltto' / 'lpips'}/ (`pip install lpips` also ships it)\n"
        f"     or pass lin_weights=PATH / set VOXELTTO_LPIPS_LIN."
    )


def _load_state(path: Path) -> dict[str, Tensor]:
    if not path.is_file():
        raise LPIPSWeightsMissing(_missing_message(f"{path} does not exist"))
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a non-weights pickle or a corrupt file: say which file
        raise ValueError(f"cannot read LPIPS weights from {path}: {e}") from e
    if not isinstance(sd, dict):
        raise ValueError(f"{path} does not hold a state dict (got {type(sd).__name__})")
    if "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    return sd


def _vgg_from_state(sd: dict[str, Tensor]) -> list[tuple[Tensor, Tensor]] | None:
    """(weight, bias) of the 13 convs from a torchvision (``features.I.*``) or lpips (``net.sliceK.I.*``)
    state dict, or None when the dict has no trunk."""
    flat: dict[int, dict[str, Tensor]] = {}
    for k, v in sd.items():
        m = re.fullmatch(r"(?:.*\.)?(?:features|slice\d)\.(\d+)\.(weight|bias)", k)
        if m:
            flat.setdefault(int(m.group(1)), {})[m.group(2)] = v
        m = re.fullmatch(r"(?:.*\.)?convs\.(\d+)\.(weight|bias)", k)  # LPIPSVGG.state_dict()
        if m and int(m.group(1)) < len(TV_CONV_INDICES):
            flat.setdefault(TV_CONV_INDICES[int(m.group(1))], {})[m.group(2)] = v
    if not flat:
        return None
    out = []
    for i in TV_CONV_INDICES:
        if i not in flat or set(flat[i]) != {"weight", "bias"}:
            raise ValueError(f"VGG16 weights lack features.{i}.weight/bias (found layers {sorted(flat)})")
        out.append((flat[i]["weight"], flat[i]["bias"]))
    return out


def _lins_from_state(sd: dict[str, Tensor]) -> list[Tensor] | None:
    found: dict[int, Tensor] = {}
    for k, v in sd.items():
        m = re.fullmatch(r"(?:.*\.)?lins?\.?(\d)(?:\.model\.\d)?\.weight", k)
        if m:
            found[int(m.group(1))] = v
    if not found:
        return None
    if sorted(found) != [0, 1, 2, 3, 4]:
        raise ValueError(f"LPIPS head weights must hold lin0..lin4, found {sorted(found)}")
    return [found[i] for i in range(5)]


def _default_vgg_path() -> Path | None:
    env = os.environ.get("VOXELTTO_LPIPS_VGG")
    if env:
        return Path(env)
    p = Path(torch.hub.get_dir()) / "checkpoints" / "vgg16-397923af.pth"
    return p if p.is_file() else None


def _default_lin_path() -> Path | None:
    env = os.environ.get("VOXELTTO_LPIPS_LIN")
    if env:
        return Path(env)
    try:
        spec = importlib.util.find_spec("lpips")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        p = Path(spec.origin).parent / "weights" / "v0.1" / "vgg.pth"
        if p.is_file():
            return p
    p = Path.home() / ".cache" / "voxeltto" / "lpips" / "vgg.pth"
    return p if p.is_file() else None


def _load_part(given, default_path, from_state, missing: str, entries: str):
    """One part of the network from the file ``given`` or the default lookup: LPIPSWeightsMissing
    when there is no file, ValueError when the file lacks the part's entries."""
    p = Path(given) if given is not None else default_path()
    if p is None:
        raise LPIPSWeightsMissing(_missing_message(missing))
    part = from_state(_load_state(p))
    if part is None:
        raise ValueError(f"{p} holds no {entries} entries")
    return part


class LPIPSVGG(nn.Module):
    """LPIPS-VGG distance. Frozen parameters; differentiable with respect to the images."""

    def __init__(self) -> None:
        """Uninitialised layers (skip_init: 15 M parameters are not worth a random init); build with
        :meth:`from_files` or fill with :meth:`load_parts`."""
        super().__init__()
        convs = []
        cin = 3
        for v in _VGG_CFG:
            if v == "M":
                continue
            convs.append(skip_init(nn.Conv2d, cin, v, 3, padding=1))
            cin = v
        self.convs = nn.ModuleList(convs)
        self.lins = nn.ModuleList(skip_init(nn.Conv2d, c, 1, 1, bias=False) for c in VGG_CHANNELS)
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def load_parts(self, vgg: list[tuple[Tensor, Tensor]], lins: list[Tensor]) -> LPIPSVGG:
        for conv, (w, b) in zip(self.convs, vgg, strict=True):
            if w.shape != conv.weight.shape or b.shape != conv.bias.shape:
                raise ValueError(f"VGG16 conv weight has shape {tuple(w.shape)}, expected "
                                 f"{tuple(conv.weight.shape)}")
            conv.weight.copy_(w)
            conv.bias.copy_(b)
        for lin, w in zip(self.lins, lins, strict=True):
            if w.shape != lin.weight.shape:
                raise ValueError(f"LPIPS head weight has shape {tuple(w.shape)}, "
                                 f"expected {tuple(lin.weight.shape)}")
            lin.weight.copy_(w)
        return self

    @staticmethod
    @torch.no_grad()
    def from_files(vgg_weights: str | Path | None = None, lin_weights: str | Path | None = None,
                   *, weights: str | Path | None = None) -> LPIPSVGG:
        """Build from weight files (see the module docstring for the search order)."""
        vgg = lins = None
        if weights is not None:
            sd = _load_state(Path(weights))
            vgg, lins = _vgg_from_state(sd), _lins_from_state(sd)
        if vgg is None:
            vgg = _load_part(vgg_weights, _default_vgg_path, _vgg_from_state, "no VGG16 trunk weights",
                             "VGG16 'features.N.weight'")
        if lins is None:
            lins = _load_part(lin_weights, _default_lin_path, _lins_from_state,
                              "no LPIPS linear-head weights",
                              "LPIPS 'lin0..lin4'")
        return LPIPSVGG().load_parts(vgg, lins)

    def save_safetensors(self, path: str | Path) -> Path:
        """Write trunk and heads as one safetensors file (loadable with ``from_files(weights=...)``),
        atomically."""
        from safetensors.torch import save_file


        path = Path(path)
        with atomic_path(path) as tmp:
            save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, str(tmp))
        return path

    def features(self, x: Tensor) -> list[Tensor]:
        """The five unit-normalised VGG taps of images already mapped by the scaling layer."""
        taps = []
        h = x
        ci = 0
        for v in _VGG_CFG:
            if v == "M":
                h = F.max_pool2d(h, 2, 2)
                continue
            h = F.relu(self.convs[ci](h))
            if ci in _TAP_AFTER:
                # the lpips package adds eps to the norm (not under the square root)
                taps.append(h / (h.pow(2).sum(1, keepdim=True).sqrt() + 1e-10))
            ci += 1
        return taps

    def forward(self, pred: Tensor, target: Tensor, *, normalize: bool = True) -> Tensor:
        """pred, target: (N, 3, H, W) in [0, 1] (``normalize``) or [-1, 1]. Returns (N,)."""
        if pred.dim() != 4 or pred.shape[1] != 3 or pred.shape != target.shape:
            raise ValueError(f"lpips: expected two (N, 3, H, W) images of one shape, got {tuple(pred.shape)} "
                             f"and {tuple(target.shape)}")
        if normalize:
            pred, target = 2 * pred - 1, 2 * target - 1
        shift, scale = self.shift.to(pred), self.scale.to(pred)
        n = pred.shape[0]
        # one trunk pass over both images
        taps = self.features((torch.cat([pred, target]) - shift) / scale)
        total = pred.new_zeros(n)
        for lin, f in zip(self.lins, taps, strict=True):
            d = (f[:n] - f[n:]) ** 2
            total = total + lin(d).mean(dim=(1, 2, 3))
        return total


_CACHE: dict[tuple, LPIPSVGG] = {}


def load_lpips_vgg(vgg_weights: str | Path | None = None, lin_weights: str | Path | None = None, *,
                   weights: str | Path | None = None, device: torch.device | str = "cpu",
                   dtype: torch.dtype = torch.float32) -> LPIPSVGG:
    """A cached :class:`LPIPSVGG` on ``device``/``dtype`` (loaded once per argument set)."""
    key = (str(vgg_weights), str(lin_weights), str(weights), os.environ.get("VOXELTTO_LPIPS_VGG"),
           os.environ.get("VOXELTTO_LPIPS_LIN"), str(torch.device(device)), dtype)
    if key not in _CACHE:
        net = LPIPSVGG.from_files(vgg_weights, lin_weights, weights=weights)
        _CACHE[key] = net.to(device=device, dtype=dtype)
    return _CACHE[key]


def lpips_vgg(pred: Tensor, target: Tensor, *, net: LPIPSVGG | None = None, reduction: str = "none",
              **load_kwargs) -> Tensor:
    """LPIPS-VGG of (N, 3, H, W) images in [0, 1]: (N,) or the mean (``reduction="mean"``).

    ``net`` is a loaded :class:`LPIPSVGG`; otherwise one is loaded with ``load_kwargs`` (see
    :func:`load_lpips_vgg`) on the images' device and dtype.
    """
    if net is None:
        net = load_lpips_vgg(device=pred.device, dtype=pred.dtype, **load_kwargs)
    v = net(pred, target)
    if reduction == "mean":
        return v.mean()
    if reduction != "none":
        raise ValueError(f"reduction must be 'none' or 'mean', got {reduction!r}")
    return v
