"""Event rectification with a forward (distorted → rectified) per-pixel map, and building such a map with OpenCV.

DSEC ships the map (``rectify_map.h5``: ``rectify_map[y_raw, x_raw] = (x_rect, y_rect)``); for M3ED it is computed
from the calibration. ``cv2.initUndistortRectifyMap`` gives the *backward* map that ``cv2.remap`` needs, which is
the wrong direction for events, so the forward map is computed point-wise with ``cv2.undistortPoints`` (which
solves exactly the distorted → rectified mapping; eventvppstereo instead inverts the backward map by fixed-point
iterations, an approximation of the same thing).
"""
from __future__ import annotations

import numpy as np

from ..events import Events
from ..jit import kernel


def rectified_coordinates(events: Events, rectify_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float rectified coordinates of each event: ``rectify_map[y, x]``.

    Args:
        events: raw-coordinate events (x < map width, y < map height).
        rectify_map: (H, W, 2) float32, ``[..., 0]`` = rectified x, ``[..., 1]`` = rectified y.
    Returns:
        (x_rect, y_rect), float32 arrays of shape (n,).
    """
    xy = rectify_map[events.y, events.x]
    return xy[:, 0].astype(np.float32, copy=False), xy[:, 1].astype(np.float32, copy=False)


@kernel
def _rectify_lookup(x, y, rmap, width, height, out_x, out_y, keep):
    n_kept = 0
    for i in range(x.shape[0]):
        xr = rmap[y[i], x[i], 0]
        yr = rmap[y[i], x[i], 1]
        inside = xr >= 0.0 and xr < width and yr >= 0.0 and yr < height
        keep[i] = inside
        if inside:
            out_x[n_kept] = np.uint16(xr)  # truncation = floor for xr >= 0
            out_y[n_kept] = np.uint16(yr)
            n_kept += 1
    return n_kept


def rectify_events(events: Events, rectify_map: np.ndarray, width: int, height: int) -> Events:
    """Events moved to rectified pixel coordinates, as eventvppstereo does (and the paper's numbers use).

    Events whose rectified position falls outside ``0 <= x < width``, ``0 <= y < height`` are dropped; the kept
    float coordinates are truncated to integers (= floor, since they are >= 0). Time and polarity are unchanged.
    """
    n = len(events)
    if n == 0:
        return events
    rmap = np.ascontiguousarray(rectify_map, dtype=np.float32)
    h, w = rmap.shape[:2]
    if int(events.x.max()) >= w or int(events.y.max()) >= h:
        raise ValueError(f"events outside the {w}x{h} rectify map")
    out_x = np.empty(n, np.uint16)
    out_y = np.empty(n, np.uint16)
    keep = np.empty(n, np.bool_)
    m = _rectify_lookup(events.x, events.y, rmap, np.float32(width), np.float32(height), out_x, out_y, keep)
    if m == n:
        return Events(x=out_x, y=out_y, t=events.t, p=events.p)
    return Events(x=out_x[:m], y=out_y[:m], t=events.t[keep], p=events.p[keep])


def forward_rectify_map(K: np.ndarray, D: np.ndarray, R: np.ndarray, P: np.ndarray, width: int, height: int,
                        distortion_model: str = "radtan") -> np.ndarray:
    """The (height, width, 2) float32 forward map of a camera: raw pixel (x, y) → rectified (x, y).

    Args:
        K: 3x3 raw intrinsics; D: distortion coefficients (radtan: k1, k2, p1, p2[, k3]; equidistant: k1..k4);
        R: 3x3 rectifying rotation; P: 3x4 (or 3x3) rectified projection.
        distortion_model: ``radtan`` (= ROS ``plumb_bob``) or ``equidistant`` (= ROS ``equidistant``, fisheye).
    """
    import cv2

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
    K = np.asarray(K, np.float64).reshape(3, 3)
    D = np.asarray(D, np.float64).ravel()
    R = np.asarray(R, np.float64).reshape(3, 3)
    P = np.asarray(P, np.float64).reshape(3, -1)
    if distortion_model in ("radtan", "plumb_bob"):
        # More iterations than OpenCV's default 5, so strong distortion at the borders converges too.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        out = cv2.undistortPointsIter(pts, K, D, R, P, crit)
    elif distortion_model in ("equidistant", "fisheye"):
        out = cv2.fisheye.undistortPoints(pts, K, D[:4], R=R, P=P)
    else:
        raise ValueError(f"unsupported distortion model {distortion_model!r} (radtan or equidistant)")
    return out.reshape(height, width, 2).astype(np.float32)
