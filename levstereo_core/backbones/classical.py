"""``classical``: the embedded stereo backbone that needs no weights (the default).

Semi-global matching (Hirschmüller 2008) on event stacks of any of the eight representations:

1. **Per-channel normalisation.** Channel values have any scale and sign (MDES −1/0/+1, signed voxel sums,
   TORE in [0, 1] with empty = 1 …). Each channel c is mapped with the *same* affine map in both views,
   ``[mean_c − kσ_c, mean_c + kσ_c] → [0, L]`` (mean and σ over both views), and quantised to ``L = ⌊255 / C⌋``
   levels, so that the sum over channels of a per-channel difference fits in 8 bits. Constant channels drop out.
2. **Cost.** Σ_c min(|qL_c(x) − qR_c(x − d)|, T) (truncated absolute differences, all channels), box-summed over
   a (2r+1)² window and scaled to uint8 (0 = perfect, 255 = the worst possible cost).
3. **Guided modulation** (when hints are given): at every hinted pixel the cost vector gets the additive
   Guided penalty of :func:`levstereo_core.guided.guided_cost_penalty` (the same Gaussian as the paper's
   multiplicative similarity weights, read as a cost: ``λ · (−log w(δ))``).
4. **Semi-global aggregation** along 8 (or 4) paths with penalties P1 (|Δd| = 1) and P2 (|Δd| > 1).
5. **Selection**: winner-takes-all, uniqueness test, parabola sub-pixel refinement, left–right consistency check
   (right disparities from the same aggregated volume), and invalid (0) where the left window has no texture —
   event stacks are empty where nothing moves, and such pixels carry nothing to match.

Runs in numba on all cores (two independent aggregation sweeps), releases the GIL. Output: (H, W) float32
disparity in pixels, 0 = invalid. Candidates are ``0 … max_disparity − 1``; a disparity of 0 is reported as invalid.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numba
import numpy as np

from levstereo_core.backbones import _sgm
from levstereo_core.config import ConfigError, from_mapping, param
from levstereo_core import guided

__all__ = ["ClassicalConfig", "ClassicalBackbone", "create", "StackError"]


class StackError(ValueError):
    """The input stacks do not form a valid stereo pair (shape, dtype, non-finite values); the message says why."""


@dataclass(frozen=True)
class ClassicalConfig:
    """Parameters of the classical semi-global matcher (defaults tuned on the synthetic benchmark)."""

    max_disparity: int = param(192, "number of disparity candidates (0 … max_disparity − 1), as the paper's backbone")
    cost: str = param("sad", "matching cost: sad = truncated absolute differences summed over channels",
                      choices=("sad",))
    window_radius: int = param(2, "cost window radius r: (2r+1)² pixels (0 … 7)")
    truncation: float = param(0.5, "per-channel absolute difference truncation, fraction of a channel's range")
    normalisation_sigma: float = param(3.0, "per-channel range mapped to the 8-bit levels: mean ± k·std")
    paths: int = param(8, "semi-global aggregation paths", choices=(4, 8))
    p1: int = param(6, "penalty for a disparity change of 1 px between neighbours (cost units, 0 … 255)")
    p2: int = param(48, "penalty for a larger disparity change (cost units, ≥ p1)")
    uniqueness_ratio: float = param(5.0, "percent by which the best cost must beat candidates farther than 1 px")
    lr_tolerance: int = param(1, "left–right check tolerance in px (negative disables the check)")
    subpixel: bool = param(True, "parabola sub-pixel refinement")
    min_texture: float = param(0.1, "minimum window texture (fraction of one channel's range) to attempt a match")
    guided_k: float = param(10.0, "Guided: peak of the Gaussian weight at the hint (paper: 10)")
    guided_c: float = param(0.1, "Guided: Gaussian width in px (paper: 0.1)")
    guided_cost_scale: float = param(1.0, "Guided: cost units per unit of −log weight (λ)")
    num_threads: int = param(0, "numba threads (0 = all available)")

    def __post_init__(self) -> None:
        if not 1 <= self.max_disparity <= 1024:
            raise ConfigError(f"max_disparity must be in 1 … 1024, got {self.max_disparity}")
        if not 0 <= self.window_radius <= 7:
            raise ConfigError(f"window_radius must be in 0 … 7, got {self.window_radius}")
        if not 0 < self.truncation <= 1:
            raise ConfigError(f"truncation must be in (0, 1], got {self.truncation}")
        if not self.normalisation_sigma > 0:
            raise ConfigError(f"normalisation_sigma must be positive, got {self.normalisation_sigma}")
        if not (0 <= self.p1 <= self.p2 <= 2048):
            raise ConfigError(f"need 0 ≤ p1 ≤ p2 ≤ 2048, got p1={self.p1}, p2={self.p2}")
        if not 0 <= self.uniqueness_ratio < 100:
            raise ConfigError(f"uniqueness_ratio must be in [0, 100), got {self.uniqueness_ratio}")
        if self.paths not in (4, 8):
            raise ConfigError(f"paths must be 4 or 8, got {self.paths}")
        if self.guided_k <= 0 or self.guided_c <= 0 or self.guided_cost_scale < 0:
            raise ConfigError("guided_k and guided_c must be positive and guided_cost_scale non-negative")
        if self.num_threads < 0:
            raise ConfigError(f"num_threads must be ≥ 0, got {self.num_threads}")


class _Workspace:
    """Large buffers reused between calls of the same size (page-faulting 180 MB per call would cost ~40 ms)."""

    def __init__(self, channels: int, height: int, width: int, num_disparities: int):
        C, H, W, D = channels, height, width, num_disparities
        self.key = (C, H, W, D)
        self.q_left = np.empty((H, C, W), np.uint8)
        self.q_right_mirror = np.empty((H, C, W + D), np.uint8)
        self.cost = np.empty((H, W, D), np.uint8)
        self.total = np.empty((H, W, D), np.uint16)
        self.texture = np.empty((H, W), np.float32)
        self.gradient = np.empty((H, W), np.int32)
        self.forward = _sgm.SweepState(W, D)
        self.backward = _sgm.SweepState(W, D)


class ClassicalBackbone:
    """Semi-global matcher on event stacks. ``predict(left, right, hints=None) -> (H, W) float32`` (0 = invalid)."""

    def __init__(self, config: ClassicalConfig | None = None):
        self.config = config or ClassicalConfig()
        self.max_disparity = self.config.max_disparity
        self._workspace: _Workspace | None = None
        self._lock = threading.Lock()  # one prediction at a time per instance (shared buffers)

    # ------------------------------------------------------------------------------------------- checks
    @staticmethod
    def _check_pair(left_stack, right_stack) -> tuple[np.ndarray, np.ndarray]:
        left = np.asarray(left_stack)
        right = np.asarray(right_stack)
        for name, s in (("left_stack", left), ("right_stack", right)):
            if s.ndim != 3:
                raise StackError(f"{name} must be a (C, H, W) stack, got shape {s.shape}")
            if not (np.issubdtype(s.dtype, np.floating) or np.issubdtype(s.dtype, np.integer)
                    or s.dtype == np.bool_):
                raise StackError(f"{name} must be numeric, got dtype {s.dtype}")
        if left.shape != right.shape:
            raise StackError(f"left_stack shape {left.shape} differs from right_stack shape {right.shape}")
        C, H, W = left.shape
        if C < 1 or H < 1 or W < 1:
            raise StackError(f"stacks must be non-empty, got shape {left.shape}")
        left = np.ascontiguousarray(left, dtype=np.float32)
        right = np.ascontiguousarray(right, dtype=np.float32)
        return left, right

    def _check_hints(self, hints, shape) -> np.ndarray | None:
        if hints is None:
            return None
        h = np.asarray(hints)
        if h.ndim == 3 and h.shape[0] == 1:
            h = h[0]
        if h.shape != shape:
            raise StackError(f"hints must be an (H, W) = {shape} map, got shape {np.shape(hints)}")
        h = np.ascontiguousarray(h, dtype=np.float32)
        if not np.all(np.isfinite(h)):
            raise StackError("hints contain non-finite values (use 0 for 'no hint')")
        return h

    def _workspace_for(self, C: int, H: int, W: int) -> _Workspace:
        key = (C, H, W, self.max_disparity)
        if self._workspace is None or self._workspace.key != key:
            self._workspace = None  # free the old buffers first
            self._workspace = _Workspace(C, H, W, self.max_disparity)
        return self._workspace

    # ------------------------------------------------------------------------------------------- stages
    def _quantise(self, left: np.ndarray, right: np.ndarray, ws: _Workspace) -> int:
        cfg = self.config
        C = left.shape[0]
        mean, std, nonfinite = _sgm.channel_statistics(left, right)
        if nonfinite:
            raise StackError(f"stacks contain {nonfinite} non-finite values (NaN/inf)")
        levels = max(1, 255 // C)
        k = float(cfg.normalisation_sigma)
        with np.errstate(divide="ignore"):
            scale = np.where(std > 0, levels / (2.0 * k * np.where(std > 0, std, 1.0)), 0.0)
        offset = np.where(std > 0, mean - k * std, 0.0)
        _sgm.quantise_pair(left, right, offset, scale, levels, self.max_disparity, ws.q_left, ws.q_right_mirror)
        return levels

    def matching_cost(self, left_stack, right_stack) -> np.ndarray:
        """The uint8 (H, W, D) cost volume of a pair (a view into the workspace; valid until the next call)."""
        left, right = self._check_pair(left_stack, right_stack)
        C, H, W = left.shape
        ws = self._workspace_for(C, H, W)
        levels = self._quantise(left, right, ws)
        self._cost(ws, C, levels)
        return ws.cost

    def _cost(self, ws: _Workspace, C: int, levels: int) -> None:
        cfg = self.config
        r = cfg.window_radius
        trunc = max(1, int(round(cfg.truncation * levels)))
        n_win = (2 * r + 1) ** 2
        # window sum ≤ n_win·C·trunc (< 2^16 since C·levels ≤ 255 and n_win ≤ 225); that bound maps to 255.
        factor = 255.0 / (n_win * C * trunc)
        rows_per_block = max(8, -(-ws.cost.shape[0] // 8))  # 8 blocks: few border re-computations, balanced
        _sgm.matching_cost(ws.q_left, ws.q_right_mirror, r, trunc, factor, rows_per_block, ws.cost)

    def _guide(self, ws: _Workspace, hints: np.ndarray) -> np.ndarray:
        """Guided modulation at the hinted pixels; returns the hinted-pixel mask."""
        cfg = self.config
        mask = hints > 0
        ys, xs = np.nonzero(mask)
        if ys.size == 0:
            return mask
        values = hints[ys, xs][None, :]  # (1, N): the penalty is per hinted pixel only, not a dense volume
        penalty = guided.guided_cost_penalty(
            self.max_disparity, values, k=cfg.guided_k, c=cfg.guided_c, scale=1, cost_scale=cfg.guided_cost_scale
        )  # (D, 1, N)
        penalty = np.ascontiguousarray(penalty[:, 0, :].T)  # (N, D)
        _sgm.apply_cost_penalty(ws.cost, ys.astype(np.int64), xs.astype(np.int64), penalty)
        return mask

    # ------------------------------------------------------------------------------------------- predict
    def predict(self, left_stack, right_stack, hints=None) -> np.ndarray:
        """Disparity of the left view.

        Args:
            left_stack, right_stack: (C, H, W) event stacks (any representation, any value range), float32
                preferred (other numeric dtypes are converted).
            hints: optional (H, W) float32 sparse disparities (0 = no hint): Guided modulation of the costs;
                hinted pixels count as content.

        Returns:
            (H, W) float32 disparity in pixels of the left view, 0 where invalid (no texture, ambiguous or
            inconsistent match, or the match would fall outside the right image).
        """
        cfg = self.config
        left, right = self._check_pair(left_stack, right_stack)
        C, H, W = left.shape
        hint_map = self._check_hints(hints, (H, W))
        with self._lock:
            if cfg.num_threads:
                numba.set_num_threads(min(cfg.num_threads, numba.config.NUMBA_NUM_THREADS))
            ws = self._workspace_for(C, H, W)
            levels = self._quantise(left, right, ws)
            self._cost(ws, C, levels)
            _sgm.texture_map(ws.q_left, max(cfg.window_radius, 1), ws.gradient, ws.texture)
            content = ws.texture >= cfg.min_texture * levels
            if hint_map is not None:
                content |= self._guide(ws, hint_map)
            ws.forward.reset()
            ws.backward.reset()
            f, b = ws.forward, ws.backward
            out = np.empty((H, W), np.float32)
            _sgm.aggregate_and_select(
                ws.cost, ws.total, cfg.paths == 8, cfg.p1, cfg.p2, content, float(cfg.uniqueness_ratio),
                cfg.lr_tolerance, cfg.subpixel, out,
                f.vert, f.diag_a, f.diag_b, f.mins, f.scratch, f.row, f.best_right, f.arg_right,
                b.vert, b.diag_a, b.diag_b, b.mins, b.scratch, b.row, b.best_right, b.arg_right)
        return out

    def __repr__(self) -> str:
        return f"ClassicalBackbone({self.config})"


def create(**config) -> ClassicalBackbone:
    """Build the classical backbone from config fields (see :class:`ClassicalConfig`); unknown keys are an error."""
    return ClassicalBackbone(from_mapping(ClassicalConfig, config))
