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


def rectify_events(events: Events, rectify_map: np.ndarray, width: int, height: int) -> Events:
    """Events moved to rectified pixel coordinates, as eventvppstereo does (and the paper's numbers use).

    Events whose rectified position falls outside ``0 <= x < width``, ``0 <= y < height`` are dropped; the kept
    float coordinates are truncated to integers (= floor, since they are >= 0). Time and polarity are unchanged.
    """
    if len(events) == 0:
        return events
    xr, yr = rectified_coordinates(events, rectify_map)
    keep = (xr >= 0) & (xr < width) & (yr >= 0) & (yr < height)
    return Events(x=xr[keep].astype(np.uint16), y=yr[keep].astype(np.uint16), t=events.t[keep], p=events.p[keep])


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
