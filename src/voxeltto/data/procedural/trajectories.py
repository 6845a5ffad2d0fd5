"""Camera paths through a procedural scene: an orbit, a walk, a video-like drift."""

from __future__ import annotations

import math

import numpy as np
import torch

from voxeltto.core import Cameras, intrinsics_matrix, look_at_w2c
from voxeltto.core.errors import InputError

from .scenes import Scene

__all__ = ["TRAJECTORY_KINDS", "make_trajectory"]

TRAJECTORY_KINDS = ("orbit", "walk", "video")


def make_trajectory(
    scene: Scene,
    n: int,
    kind: str = "video",
    height: int = 224,
    width: int = 448,
    seed: int = 0,
    *,
    hfov_deg: tuple[float, float] = (55.0, 75.0),
) -> Cameras:
    """``n`` sequential cameras (float32) moving smoothly through ``scene``'s free region.

    orbit: a circular arc around ``scene.focus``; walk: a straight forward walk with a gentle
    yaw sway; video: a smooth random path (sums of sinusoids) with a wandering look-at target and
    a little roll. One shared pinhole intrinsics per trajectory (random horizontal FoV in
    ``hfov_deg``, principal point jittered by up to 2 % of the image).
    """
    if kind not in TRAJECTORY_KINDS:
        raise InputError(f"unknown trajectory kind {kind!r}; expected one of {TRAJECTORY_KINDS}")
    if n < 1:
        raise InputError(f"need at least one camera, got n={n}")
    if height <= 0 or width <= 0:
        raise InputError(f"image size must be positive, got {height}x{width}")
    rng = np.random.default_rng([int(seed), int(scene.seed), TRAJECTORY_KINDS.index(kind), 104729])
    c0 = np.array(scene.cam_center)
    ext = np.array(scene.cam_extent)
    focus = np.array(scene.focus)
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    roll = np.zeros(n)
    if kind == "orbit":
        r = rng.uniform(*scene.orbit_radius)
        a0 = rng.uniform(0, 2 * math.pi)
        span = rng.uniform(0.5, 1.0) * 2 * math.pi * (n / max(n, 2))
        a = a0 + span * s
        y = c0[1] + ext[1] * 0.8 * np.sin(2 * math.pi * s + rng.uniform(0, 2 * math.pi))
        eye = np.stack([focus[0] + r * np.cos(a), y, focus[2] + r * np.sin(a)], -1)
        if scene.kind == "room":  # inside a room the orbit looks outwards, at the walls
            target = eye + np.stack([np.cos(a), -0.15 * np.ones(n), np.sin(a)], -1)
        else:
            target = np.repeat(focus[None], n, 0)
    elif kind == "walk":
        if scene.kind == "outdoor":
            head = np.array([0.0, 0.0, 1.0])
        else:
            ang = rng.uniform(0, 2 * math.pi)
            head = np.array([math.cos(ang), 0.0, math.sin(ang)])
        side = np.array([-head[2], 0.0, head[0]])
        reach = ext[[0, 2]].min() if scene.kind != "outdoor" else ext[2]
        off = rng.uniform(-0.5, 0.5) * (ext[0] if scene.kind == "outdoor" else reach) * side
        t = (s - 0.5) * 2.0 * reach * 0.9
        eye = (
            c0 + off + t[:, None] * head[None] + np.array([0.0, 1.0, 0.0]) * 0.03 * np.sin(s * 12.0)[:, None]
        )
        yaw = 0.25 * np.sin(2 * math.pi * s * rng.uniform(0.5, 1.5) + rng.uniform(0, 2 * math.pi))
        look = np.cos(yaw)[:, None] * head + np.sin(yaw)[:, None] * side
        if scene.kind == "object":  # walk past the object, looking at it
            eye = (
                focus
                + np.array([0.0, c0[1] - focus[1], 0.0])
                + scene.orbit_radius[1] * side * -1
                + t[:, None] * head
            )
            target = np.repeat(focus[None], n, 0)
        else:
            target = eye + look + np.array([0.0, -0.1, 0.0])
    else:  # video
        eye = np.repeat(c0[None], n, 0).astype(np.float64)
        for k in range(3):
            for _ in range(2):
                f = rng.uniform(0.2, 1.0)
                eye[:, k] += ext[k] * 0.5 * np.sin(2 * math.pi * f * s + rng.uniform(0, 2 * math.pi))
        if scene.kind == "object":
            rad = np.linalg.norm((eye - focus)[:, [0, 2]], axis=1)
            rmin = scene.orbit_radius[0]
            scale = np.maximum(1.0, rmin / np.maximum(rad, 1e-6))  # stay outside the objects
            eye[:, 0] = focus[0] + (eye[:, 0] - focus[0]) * scale
            eye[:, 2] = focus[2] + (eye[:, 2] - focus[2]) * scale
            target = focus + 0.3 * np.stack([np.sin(2 * math.pi * s + k) for k in range(3)], -1)
        else:
            ang = rng.uniform(0, 2 * math.pi) + rng.uniform(0.3, 1.2) * np.sin(2 * math.pi * s * 0.5)
            if scene.kind == "outdoor":
                ang = math.pi / 2 + 0.4 * np.sin(2 * math.pi * s * 0.5 + rng.uniform(0, 6))
            look = np.stack([np.cos(ang), -0.1 + 0.1 * np.sin(2 * math.pi * s), np.sin(ang)], -1)
            target = eye + look
        roll = 0.05 * np.sin(2 * math.pi * s * rng.uniform(0.5, 1.5) + rng.uniform(0, 6))
    w2c = look_at_w2c(torch.from_numpy(eye), torch.from_numpy(target), roll=torch.from_numpy(roll))
    hfov = math.radians(rng.uniform(*hfov_deg))
    fx = (width / 2.0) / math.tan(hfov / 2.0)
    cx = width / 2.0 + rng.uniform(-0.02, 0.02) * width
    cy = height / 2.0 + rng.uniform(-0.02, 0.02) * height
    K = intrinsics_matrix(
        torch.full((n,), fx), torch.full((n,), fx), torch.full((n,), cx), torch.full((n,), cy)
    ).to(torch.float64)
    return Cameras(w2c.float(), K.float(), height, width)
