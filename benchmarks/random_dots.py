"""The node benchmarks' scene, without ROS: a random-dot texture on a slanted plane seen by a 640×480 stereo pair
(f = 580 px, b = 0.6 m), its events and LiDAR-like hint images."""
from __future__ import annotations

import numpy as np

from levstereo_core.events import Events

W, H, F, B = 640, 480, 580.0, 0.6


def plane_disparity(x, y):
    """The benchmark scene: a slanted plane, disparity 20 px at the top to 60 px at the bottom."""
    return 20.0 + 40.0 * np.asarray(y, np.float64) / H


def random_dot_events(rng, n: int, t0: int, dt: int):
    """n events of a random-dot texture on the plane seen by both cameras (right x = left x − d)."""
    x = rng.uniform(60, W - 1, n)
    y = rng.integers(0, H, n)
    xr = x - plane_disparity(x, y)
    keep = xr >= 0
    t = np.sort(rng.integers(t0, t0 + dt, n))
    p = rng.integers(0, 2, n)
    left = Events(x=np.round(x).astype(np.uint16), y=y, t=t, p=p)
    right = Events(x=np.round(np.where(keep, xr, 0)).astype(np.uint16), y=y, t=t, p=p)
    return left[keep], right[keep]


def hint_image(rng, n_points: int = 3000):
    """A (H, W) float32 sparse disparity map: the plane's disparity at ``n_points`` random pixels, 0 elsewhere."""
    d = np.zeros((H, W), np.float32)
    y = rng.integers(0, H, n_points)
    x = rng.integers(80, W, n_points)
    d[y, x] = plane_disparity(x, y).astype(np.float32)
    return d
