"""Backbone benchmark: the classical matcher and the lite network against OpenCV's ``StereoSGBM`` on the same
event stacks.

Speed (ms per 480×640 pair, 192 disparities, wall and process CPU) and accuracy (1PE / 2PE / MAE over valid GT,
official protocol: invalid predictions count with 0; plus 1PE over the valid predictions and their density) on
frames of the project's simulator (:func:`simulated_frames`, ``levstereo_core.data.sim``): SBN event windows → the
representations of :mod:`levstereo_core.representations` → both matchers.

Synthetic pairs (used by the tests, no simulator needed) (:func:`synthetic_pair`): a slanted background plane and fronto-parallel rectangles, each carrying
a sparse random "event field" (edge-like occupancy, polarity, age) in its own texture coordinates; the left view
samples each surface at ``x``, the right view at ``x − d`` (occlusions by depth order), so the right stack is the
left one shifted by the ground-truth disparity. A band of the background and one rectangle carry no events
(empty stack regions with valid GT: a matcher should answer "invalid" there). The event fields are rendered into
(C, H, W) stacks in the value conventions of the eight representations (:data:`STACK_STYLES`).

SGBM sees the same stacks rendered to 8-bit grey images: the channel mean, min–max scaled to 0 … 255 over both
views jointly.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import gaussian_filter

from benchmarks.timing import BenchResult
from levstereo_core.evaluation.metrics import MetricsAccumulator, prediction_density

__all__ = ["SyntheticPair", "synthetic_pair", "STACK_STYLES", "render_stacks", "stacks_to_gray", "SGBM_SETTINGS",
           "make_sgbm", "sgbm_predict", "SimulatedFrame", "simulated_frames", "run"]

STACK_STYLES: dict[str, int] = {
    "histogram": 2, "mdes": 12, "concentration": 1, "voxelgrid": 12,
    "tore": 12, "timesurface": 12, "ergo12": 12, "tencode": 3,
}
"""Stack style → channel count: synthetic stand-ins with each representation's channel count, value range and
empty value (e.g. MDES −1/0/+1, signed voxel sums, TORE in [0, 1] with empty = 1)."""


@dataclass(frozen=True)
class SyntheticPair:
    """Ground truth and per-view event fields of a synthetic stereo pair.

    Attributes:
        disparity: (H, W) float32 left-view GT disparity (> 0 everywhere).
        occupancy_left, occupancy_right: (H, W) bool, pixel has an event.
        polarity_left, polarity_right: (H, W) int8 in {−1, 0, +1} (0 where no event).
        age_left, age_right: (H, W) float32 in [0, 1] (0 = newest), where an event is.
        empty_left: (H, W) bool, left pixels on a surface without events (no content by construction).
        visible_right: (H, W) bool, left pixels whose scene point is seen by the right camera (not occluded,
            not outside the right image) — the "non-occluded" pixels of stereo benchmarks.
    """

    disparity: np.ndarray
    occupancy_left: np.ndarray
    occupancy_right: np.ndarray
    polarity_left: np.ndarray
    polarity_right: np.ndarray
    age_left: np.ndarray
    age_right: np.ndarray
    empty_left: np.ndarray
    visible_right: np.ndarray


def _event_field(rng: np.random.Generator, height: int, width: int, density: float, blur: float):
    """Edge-like sparse events of a random texture on a (height, width) texture grid: occupancy, polarity, age."""
    tex = gaussian_filter(rng.random((height, width)), blur, mode="wrap")
    gy, gx = np.gradient(tex)
    mag = np.hypot(gx, gy)
    occ = (mag > np.quantile(mag, 1.0 - density)) & (rng.random((height, width)) < 0.85)
    pol = np.where(gx + 0.3 * gy >= 0, 1, -1).astype(np.int8) * occ
    age = gaussian_filter(rng.random((height, width)), 3.0, mode="wrap")
    age = ((age - age.min()) / max(np.ptp(age), 1e-9)).astype(np.float32)
    return occ, pol.astype(np.int8), age


def synthetic_pair(rng: np.random.Generator, height: int = 480, width: int = 640, max_disparity: int = 192, *,
                   n_objects: int = 4, density: float = 0.25, blur: float = 1.5,
                   empty_regions: bool = True) -> SyntheticPair:
    """A random stereo scene with known disparity (see the module docstring).

    Disparities lie in ``[0.08, 0.85] · max_disparity``: the background plane is slanted in x and y, the
    rectangles are fronto-parallel and closer (larger disparity) than the background behind them.
    """
    H, W, D = int(height), int(width), int(max_disparity)
    lo, hi = 0.08 * D, 0.85 * D
    # background plane d = a + bx·x + by·y, kept inside [lo, 0.5·hi]
    bg_lo = lo + rng.random() * 0.1 * D
    bg_hi = bg_lo + (0.25 + 0.15 * rng.random()) * D
    bx = (bg_hi - bg_lo) * rng.uniform(0.2, 0.6) / W
    by = (bg_hi - bg_lo - bx * W) / H
    layers = []  # (d0, bx, by, x0, x1, y0, y1, field) in left-view coordinates; field in texture coords u = x + pad
    pad = D + 2
    tex_w = W + 2 * pad
    field = _event_field(rng, H, tex_w, density, blur)
    bg_empty_rows = (0, int(0.12 * H)) if empty_regions else (0, 0)  # a top band without events ("sky")
    occ = field[0].copy()
    occ[bg_empty_rows[0]:bg_empty_rows[1]] = False
    layers.append((bg_lo, bx, by, -np.inf, np.inf, -np.inf, np.inf, (occ, field[1] * occ, field[2])))
    for i in range(n_objects):
        w = int(rng.uniform(0.12, 0.3) * W)
        h = int(rng.uniform(0.15, 0.4) * H)
        x0 = int(rng.uniform(0.2 * W, W - w))
        y0 = int(rng.uniform(0.15 * H, H - h))
        d = rng.uniform(0.5 * hi, hi)
        f = _event_field(rng, H, tex_w, density, blur)
        if empty_regions and i == 0:
            f = (np.zeros_like(f[0]), np.zeros_like(f[1]), f[2])
        layers.append((d, 0.0, 0.0, x0, x0 + w, y0, y0 + h, f))
    layers.sort(key=lambda layer: -layer[0])  # front (largest disparity) first; constant-disparity objects only

    ys = np.arange(H, dtype=np.float64)[:, None] * np.ones((1, W))
    xs = np.ones((H, 1)) * np.arange(W, dtype=np.float64)[None, :]

    def render(right: bool):
        disp = np.zeros((H, W), np.float64)
        occv = np.zeros((H, W), bool)
        polv = np.zeros((H, W), np.int8)
        agev = np.zeros((H, W), np.float32)
        done = np.zeros((H, W), bool)
        for d0, lbx, lby, x0, x1, y0, y1, (focc, fpol, fage) in layers:
            # left-view x of the surface point seen at this pixel: x_left = x + d(x_left, y) for the right view
            if right:
                u = (xs + d0 + lby * ys) / (1.0 - lbx)
            else:
                u = xs.copy()
            d = d0 + lbx * u + lby * ys
            inside = (u >= x0) & (u < x1) & (ys >= y0) & (ys < y1) & ~done
            ui = np.clip(np.rint(u).astype(np.int64) + pad, 0, tex_w - 1)
            yi = ys.astype(np.int64)
            disp[inside] = d[inside]
            occv[inside] = focc[yi[inside], ui[inside]]
            polv[inside] = fpol[yi[inside], ui[inside]]
            agev[inside] = fage[yi[inside], ui[inside]]
            done |= inside
        return disp.astype(np.float32), occv, polv, agev

    d_left, occ_l, pol_l, age_l = render(False)
    d_right, occ_r, pol_r, age_r = render(True)
    xr = np.rint(np.arange(W)[None, :] - d_left).astype(np.int64)
    inside = (xr >= 0) & (xr < W)
    seen = np.take_along_axis(d_right, np.clip(xr, 0, W - 1), axis=1)
    visible_right = inside & (np.abs(seen - d_left) < 1.0)
    # pixels on a surface without events (the empty rectangle, the empty background band)
    empty_left = np.zeros((H, W), bool)
    if empty_regions:
        empty_left[bg_empty_rows[0]:bg_empty_rows[1]] = True
        for d0, lbx, lby, x0, x1, y0, y1, f in layers:
            if np.isfinite(x0) and not f[0].any():
                empty_left[int(y0):int(y1), int(x0):int(x1)] = True
        # an occluding object in front of the empty band has events
        for d0, lbx, lby, x0, x1, y0, y1, f in layers:
            if np.isfinite(x0) and f[0].any():
                empty_left[int(y0):int(y1), int(x0):int(x1)] = False
    return SyntheticPair(d_left, occ_l, occ_r, pol_l.astype(np.int8), pol_r.astype(np.int8),
                         age_l.astype(np.float32), age_r.astype(np.float32), empty_left, visible_right)


def render_stacks(pair: SyntheticPair, style: str) -> tuple[np.ndarray, np.ndarray]:
    """(C, H, W) float32 left and right stacks of a pair in the value conventions of ``style``."""
    if style not in STACK_STYLES:
        raise ValueError(f"unknown stack style {style!r}; choose one of {', '.join(STACK_STYLES)}")
    return (_render_one(pair.occupancy_left, pair.polarity_left, pair.age_left, style),
            _render_one(pair.occupancy_right, pair.polarity_right, pair.age_right, style))


def _render_one(occ: np.ndarray, pol: np.ndarray, age: np.ndarray, style: str) -> np.ndarray:
    H, W = occ.shape
    pos = occ & (pol > 0)
    neg = occ & (pol < 0)
    f32 = np.float32
    if style == "histogram":  # counts 1–3 per polarity, min–max normalised per channel
        count = (1 + np.floor(3 * (1 - age))).astype(f32)
        h = np.stack([count * pos, count * neg]).astype(f32)
        return h / np.maximum(h.reshape(2, -1).max(axis=1), 1)[:, None, None]
    if style == "mdes":  # channel j: latest polarity if the event is among the newest ≈ 1/2^j
        j = np.arange(12, dtype=f32)[:, None, None]
        keep = age[None] <= np.float32(0.5) ** j * 1.0001
        return (pol[None].astype(f32) * keep * occ[None]).astype(f32)
    if style == "concentration":  # one float channel, signed, arbitrary scale
        return (pol.astype(f32) * (0.2 + 0.8 * (1 - age)) * occ)[None].astype(f32) * f32(3.7)
    if style == "voxelgrid":  # signed bilinear time splat into 12 bins, raw sums
        tau = (1 - age) * 11
        b = np.floor(tau).astype(np.int64)
        frac = (tau - b).astype(f32)
        v = np.zeros((12, H, W), f32)
        yy, xx = np.nonzero(occ)
        p = pol[yy, xx].astype(f32) * 2.0
        np.add.at(v, (b[yy, xx], yy, xx), p * (1 - frac[yy, xx]))
        nb = np.minimum(b[yy, xx] + 1, 11)
        np.add.at(v, (nb, yy, xx), p * frac[yy, xx])
        return v
    if style == "tore":  # 6 positive + 6 negative queue slots, log-age in [0, 1], empty = 1
        t = np.ones((12, H, W), f32)
        for k in range(6):
            slot_age = np.clip(age + 0.12 * k, 0, 1) ** 0.5
            t[k] = np.where(pos, slot_age, 1.0)
            t[6 + k] = np.where(neg, slot_age, 1.0)
        return t
    if style == "timesurface":  # 6 slices × 2 polarities, exp decay, never-hit ≈ small constant
        ts = np.empty((12, H, W), f32)
        for j in range(6):
            seen = age >= (5 - j) / 6.0  # causal slices: older events appear in earlier slices
            val = np.exp(-(age - (5 - j) / 6.0) * 3).astype(f32)
            never = f32(np.exp(-3.0 - 0.1 * j))
            ts[2 * j] = np.where(neg & seen, val, never)
            ts[2 * j + 1] = np.where(pos & seen, val, never)
        return (ts - ts.min()) / max(float(np.ptp(ts)), 1e-9)
    if style == "ergo12":  # mixed features in [0, 1]
        chans = [
            occ * (1 - pol.astype(f32) ** 2 * 0.5), neg * age * 0.3, neg * (age > 0.3), (pos.astype(f32) - neg) * (age < 0.12),
            pos * (age < 0.25), occ * (age < 0.12) * 2, pos * (1 - age), neg * (age < 0.25), neg * (1 - age),
            pos * (1 - age) ** 2, occ * (age < 0.5) * (1 - age), occ * (age > 0.6),
        ]
        e = np.stack([np.asarray(c, f32) for c in chans])
        mn = e.reshape(12, -1).min(axis=1)[:, None, None]
        rng_ = np.ptp(e.reshape(12, -1), axis=1)[:, None, None]
        return np.where(rng_ > 0, (e - mn) / np.where(rng_ > 0, rng_, 1), 0).astype(f32)
    # tencode: R = ON, G = age code, B = OFF, /255
    return np.stack([pos * 1.0, occ * (1 - age), neg * 1.0]).astype(f32)


def stacks_to_gray(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stacks as 8-bit grey images for SGBM: channel mean, min–max over both views jointly → 0 … 255."""
    gl = left.mean(axis=0)
    gr = right.mean(axis=0)
    lo = min(gl.min(), gr.min())
    span = max(gl.max(), gr.max()) - lo
    if span <= 0:
        return np.zeros(gl.shape, np.uint8), np.zeros(gr.shape, np.uint8)
    scale = 255.0 / span
    return (np.rint((gl - lo) * scale).astype(np.uint8), np.rint((gr - lo) * scale).astype(np.uint8))


SGBM_SETTINGS = dict(block_size=5, p1_factor=16, p2_factor=64, uniqueness=5, disp12_max_diff=1)
"""OpenCV SGBM settings: the best of a grid (block 3/5/7/9, P1/P2 = 4/16, 8/32, 16/64 · b², uniqueness 5/10,
speckle filter on/off) on the same simulator frames the classical matcher was tuned on."""


def make_sgbm(max_disparity: int = 192, *, block_size: int = SGBM_SETTINGS["block_size"], mode: str = "sgbm"):
    """OpenCV StereoSGBM (MODE_SGBM: 5 paths, single-threaded) with :data:`SGBM_SETTINGS`."""
    import cv2

    modes = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
             "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}
    num = int(np.ceil(max_disparity / 16) * 16)
    b2 = block_size * block_size
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=block_size,
                                 P1=SGBM_SETTINGS["p1_factor"] * b2, P2=SGBM_SETTINGS["p2_factor"] * b2,
                                 disp12MaxDiff=SGBM_SETTINGS["disp12_max_diff"],
                                 uniquenessRatio=SGBM_SETTINGS["uniqueness"], speckleWindowSize=0, speckleRange=0,
                                 mode=modes[mode])


def sgbm_predict(matcher, gray_left: np.ndarray, gray_right: np.ndarray) -> np.ndarray:
    """(H, W) float32 disparity of SGBM, 0 where SGBM marks the pixel invalid."""
    raw = matcher.compute(gray_left, gray_right)
    disp = raw.astype(np.float32) / 16.0
    disp[raw <= 0] = 0.0
    return disp


# ------------------------------------------------------------------------------------------- simulator frames
@dataclass(frozen=True, eq=False)
class SimulatedFrame:
    """One evaluation frame of the simulator: the SBN event windows of both cameras and the GT disparity."""

    seed: int
    t_d: int
    left: object  # levstereo_core.events.Events
    right: object
    disparity: np.ndarray  # (H, W) float32, 0 = no GT


def simulated_frames(seeds, *, duration_s: float, num_events: int, frames_per_seed: int) -> list[SimulatedFrame]:
    """GT frames of simulated recordings (``levstereo_core.data.sim``, 640×480 default rig) with their event windows.

    Per seed, the last ``frames_per_seed`` GT frames that have ``num_events`` events before them in both cameras;
    windows as the official protocol: the N events before ``t_d`` (SBN), cropped to the common time range.
    """
    from levstereo_core.data.datasets.records import DisparityFrame
    from levstereo_core.events import concatenate
    from levstereo_core.pipeline import FusionConfig, crop_to_common_range, window_from_events
    from levstereo_core.data.sim import EventChunk, SimConfig, Simulation

    config = FusionConfig(num_events=int(num_events))
    out = []
    for seed in seeds:
        chunks = {"left": [], "right": []}
        gts = []
        for item in Simulation(SimConfig(seed=int(seed), duration_s=float(duration_s))).items():
            if isinstance(item, EventChunk):
                chunks[item.camera].append(item.events)
            elif isinstance(item, DisparityFrame):
                gts.append(item)
        streams = {cam: concatenate(c) for cam, c in chunks.items()}
        usable = []
        for gt in gts:
            left = window_from_events(streams["left"], gt.t_ns, config)
            right = window_from_events(streams["right"], gt.t_ns, config)
            if len(left) == num_events and len(right) == num_events:
                left, right = crop_to_common_range(left, right)
                disparity = np.nan_to_num(np.asarray(gt.disparity, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
                usable.append(SimulatedFrame(int(seed), int(gt.t_ns), left, right, disparity))
        out.extend(usable[-frames_per_seed:])
    return out


# ------------------------------------------------------------------------------------------- benchmark
def _interleaved_ms(fns: dict, repeat: int) -> dict:
    """Median wall and process-CPU time (ms) of each ``fns[name]()``, timed in interleaved rounds (after one
    warm-up call each), so that a load change on the shared machine hits every contender alike."""
    for fn in fns.values():
        fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (float(np.median(wall[k]) * 1e3), float(np.median(cpu[k]) * 1e3)) for k in fns}


def _stacks(frame: SimulatedFrame, representation: str, height: int, width: int):
    from levstereo_core import representations

    return (representations.build(representation, frame.left, height, width),
            representations.build(representation, frame.right, height, width))


TIMED_REPRESENTATIONS = ("mdes", "histogram")
"""The representations whose backbones are timed (on the first frame, every timed row interleaved in one loop)."""

LITE_VARIANTS: dict[str, tuple[str, bool, str]] = {
    "lite": ("full", False, ""),
    "lite_compiled": ("full", True, "lite.compile (torch.compile)"),
    "lite_half": ("half", False, "lite.width half"),
    "lite_half_compiled": ("half", True, "lite.width half + lite.compile"),
}
"""The timed lite rows: variant → (``lite.width``, ``lite.compile``, the options as the row names them)."""


def _lite_backbone(representation: str, max_disparity: int, compile: bool = False, width: str = "full"):
    """lite with its shipped baseline weights for ``representation`` at ``width``, untrained where none are shipped
    (the timing does not depend on the weights); ``compile``: through torch.compile."""
    from levstereo_core.backbones import make_backbone
    from levstereo_core.backbones.lite import shipped_path

    shipped = shipped_path(representation, "baseline", width).is_file()
    return make_backbone("lite", representation=representation, max_disparity=max_disparity, width=width,
                         weights="baseline" if shipped else "none", device="cpu", compile=compile)


def run(quick: bool = False) -> list[BenchResult]:
    """Classical vs SGBM at 480×640, 192 disparities, on simulator frames: time and accuracy.

    Seeds 2, 3 (the matchers were tuned on seed 1). Full run: 2 frames per seed, SBN N = 500 000, all eight
    representations (Concentration with an *untrained* net: a 1-channel input, not the paper's). Quick: one
    frame, N = 300 000, three representations.
    """
    from levstereo_core.backbones import make_backbone

    H, W, D = 480, 640, 192
    if quick:
        frames = simulated_frames([2], duration_s=0.4, num_events=300_000, frames_per_seed=1)
        reps = ["mdes", "histogram", "tore"]
        repeat = 5
    else:
        frames = simulated_frames([2, 3], duration_s=0.6, num_events=500_000, frames_per_seed=2)
        reps = ["histogram", "mdes", "concentration", "voxelgrid", "tore", "timesurface", "ergo12", "tencode"]
        repeat = 15
    if not frames:
        raise RuntimeError("the simulator produced no usable frame (too few events before every GT frame)")
    classical = make_backbone("classical", max_disparity=D)
    full_range = make_backbone("classical", max_disparity=D, prune_range=False)
    sgbm = make_sgbm(D)
    # the benchmark's concentration stacks are already reduced to one channel; lite takes the 12-channel MDES input
    lite = {rep: _lite_backbone(rep, D) for rep in reps if rep != "concentration"}
    timed_lite, compile_s = {}, {}  # (variant, representation) → backbone timed on the first frame
    for rep in TIMED_REPRESENTATIONS:
        for variant, (width, compile, _) in LITE_VARIANTS.items():
            # the plain full-width row times the backbone the accuracy rows use
            backbone = lite[rep] if (width, compile) == ("full", False) else _lite_backbone(rep, D, compile, width)
            timed_lite[(variant, rep)] = backbone
            if compile:
                t0 = time.perf_counter()
                backbone.prepare(H, W)
                compile_s[(variant, rep)] = time.perf_counter() - t0
    acc = {k: MetricsAccumulator() for k in ("classical", "sgbm", "lite")}
    acc_valid = {k: MetricsAccumulator(only_predicted=True) for k in ("classical", "sgbm", "lite")}
    density = {k: [] for k in ("classical", "sgbm", "lite")}
    searched = []
    timings = {}
    for i, frame in enumerate(frames):
        for rep in reps:
            left, right = _stacks(frame, rep, H, W)
            gray_l, gray_r = stacks_to_gray(left, right)
            preds = {"classical": classical.predict(left, right), "sgbm": sgbm_predict(sgbm, gray_l, gray_r)}
            if rep in lite:
                preds["lite"] = lite[rep].predict(left, right)
            searched.append(classical.last_candidates[1])
            for k, pred in preds.items():
                acc[k].add(pred, frame.disparity)
                acc_valid[k].add(pred, frame.disparity)
                density[k].append(prediction_density(pred, frame.disparity))
            if i == 0 and rep in TIMED_REPRESENTATIONS:
                measured = _interleaved_ms({
                    "classical": lambda: classical.predict(left, right),
                    "full": lambda: full_range.predict(left, right),
                    "sgbm": lambda: sgbm_predict(sgbm, gray_l, gray_r),
                    **{variant: (lambda b=timed_lite[(variant, rep)]: b.predict(left, right))
                       for variant in LITE_VARIANTS},
                }, repeat)
                for k, v in measured.items():
                    timings[(rep, k)] = v
                timings[(rep, "load")] = os.getloadavg()[0]
                timings[(rep, "searched")] = classical.last_candidates[1]
    m = {k: a.result()[0] for k, a in acc.items()}
    mv = {k: a.result()[0] for k, a in acc_valid.items()}
    n = acc["classical"].count
    where = f"{n} simulator frame×representation pairs, seeds {sorted({f.seed for f in frames})}"
    out = []
    for rep in TIMED_REPRESENTATIONS:
        c = timings[(rep, "classical")]
        f = timings[(rep, "full")]
        g = timings[(rep, "sgbm")]
        C = STACK_STYLES[rep]
        load = timings[(rep, "load")]
        out.append(BenchResult(f"classical predict 480x640 D=192, {rep} (C={C})", c[0], "ms", target=300.0,
                               note=f"process CPU {c[1]:.0f} ms, searched {timings[(rep, 'searched')]} candidates, "
                                    f"load avg {load:.1f}"))
        out.append(BenchResult(f"classical, full 192-candidate search, {rep}", f[0], "ms", target=300.0,
                               note=f"process CPU {f[1]:.0f} ms"))
        out.append(BenchResult(f"OpenCV StereoSGBM 480x640 D=192, {rep} as 8-bit", g[0], "ms",
                               note=f"process CPU {g[1]:.0f} ms"))
        for variant, (_, compile, options) in LITE_VARIANTS.items():
            backbone, t = timed_lite[(variant, rep)], timings[(rep, variant)]
            notes = [f"process CPU {t[1]:.0f} ms"]
            if compile:
                notes += ["compiled" if backbone.compiled else "compile FAILED, uncompiled",
                          f"compiling took {compile_s[(variant, rep)]:.1f} s before the timing"]
            notes.append(f"weights {backbone.weights_path.name if backbone.weights_path else 'untrained'}")
            if not options:
                notes.append(f"target: <= 40 ms and faster than classical ({c[0]:.1f} ms in this run)")
            label = f", {options}" if options else f" (torch {torch.get_num_threads()} threads)"
            out.append(BenchResult(f"lite predict 480x640 D=192, {rep}{label}", t[0], "ms", target=min(40.0, c[0]),
                                   note="; ".join(notes)))
    for key, unit in (("1PE", "%"), ("2PE", "%"), ("MAE", "px")):
        out.append(BenchResult(f"classical {key} (official: invalid counts)", m["classical"][key], unit, note=where))
        out.append(BenchResult(f"SGBM {key} (official: invalid counts)", m["sgbm"][key], unit, note=where))
    if all(b.weights_path for b in lite.values()):
        for key, unit in (("1PE", "%"), ("2PE", "%"), ("MAE", "px")):
            out.append(BenchResult(f"lite (shipped baseline weights) {key}", m["lite"][key], unit, note=where))
    for k, name in (("classical", "classical"), ("sgbm", "SGBM")):
        out.append(BenchResult(f"{name} 1PE over its valid predictions", mv[k]["1PE"], "%"))
        out.append(BenchResult(f"{name} density (valid predictions on valid GT)", float(np.mean(density[k])), "%"))
    out.append(BenchResult("classical candidates searched (median, of 192)", float(np.median(searched)), ""))
    return out
