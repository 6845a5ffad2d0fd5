"""The cameras of a scene spec: a smooth path, OpenCV world-to-camera, pixel intrinsics."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from voxeltto.core import look_at_w2c

from .settings import FOCAL_FRACTION


def look_at(eye, target, roll: float = 0.0) -> np.ndarray:
    """OpenCV w2c (4, 4) float64 of a camera at ``eye`` looking at ``target``, world up +y
    (:func:`voxeltto.core.look_at_w2c`)."""
    eye, target = torch.as_tensor(np.asarray(eye, float)), torch.as_tensor(np.asarray(target, float))
    return look_at_w2c(eye, target, roll=float(roll)).numpy()


def make_cameras(spec: dict[str, Any], n: int, res: int, seed: int | None = None):
    """``n`` OpenCV cameras (w2c (n, 4, 4), K (n, 3, 3), float64, already rounded to float32) on the
    scene's smooth path; fx = fy = FOCAL_FRACTION * res, principal point at the image centre."""
    cam = spec["camera"]
    rng = np.random.default_rng([int(spec["seed"] if seed is None else seed), 0xCA7])
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    ph = rng.uniform(0, 2 * math.pi, 6)
    wob = [np.sin(2 * math.pi * s * rng.uniform(0.4, 0.9) + ph[i]) for i in range(6)]
    roll = 0.03 * wob[5]
    if cam["type"] == "arc":
        a = cam["a0"] + cam["span"] * (s - 0.5)
        rx, rz = cam["radii"]
        h0, h1 = cam["height"]
        eye = np.stack([rx * np.cos(a), (h0 + h1) / 2 + (h1 - h0) / 2 * wob[0], rz * np.sin(a)], -1)
        t = np.asarray(cam["target"], float)
        tw = cam["target_wander"]
        target = t + np.stack([tw * wob[1], 0.15 * wob[2], tw * wob[3]], -1)
    elif cam["type"] == "orbit":
        a = cam["a0"] + cam["span"] * s
        e0, e1 = cam["elevation"]
        el = (e0 + e1) / 2 + (e1 - e0) / 2 * wob[0]
        r = cam["radius"] * (1.0 + 0.06 * wob[1])
        c = np.asarray(cam["center"], float)
        eye = c + np.stack([r * np.cos(el) * np.cos(a), r * np.sin(el), r * np.cos(el) * np.sin(a)], -1)
        target = c + np.stack([0.1 * wob[2], 0.05 * wob[3], 0.1 * wob[4]], -1)
    else:  # walk down the street (+z), looking ahead and a little to the side
        x0, _, z0 = cam["start"]
        h0, h1 = cam["height"]
        z = z0 + cam["length"] * s
        x = x0 + 0.6 * wob[0]
        y = (h0 + h1) / 2 + (h1 - h0) / 2 * wob[1]
        eye = np.stack([x, y, z], -1)
        yaw = cam["yaw"] + cam["sway"] * wob[2]
        look = np.stack([np.sin(yaw), 0.04 + 0.04 * wob[3], np.cos(yaw)], -1)
        target = eye + 10.0 * look
    w2c = np.stack([look_at(eye[i], target[i], float(roll[i])) for i in range(n)])
    f = FOCAL_FRACTION * res
    K = np.array([[f, 0.0, res / 2.0], [0.0, f, res / 2.0], [0.0, 0.0, 1.0]])
    K = np.repeat(K[None], n, 0)
    return w2c.astype(np.float32).astype(np.float64), K.astype(np.float32).astype(np.float64)
