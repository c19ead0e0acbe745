"""Disparity error metrics of the official evaluation protocol (docs/spec/official_code.md §6.5), per image and averaged
over frames.

Per image, over the pixels with valid ground truth (``gt > 0``):

* ``nPE`` = 100 · fraction of pixels with ``|pred − gt| > n`` (strict ``>``), n = 1, 2, 3 (percent);
* ``MAE`` (the official "EPE") = mean ``|pred − gt|``;
* ``RMSE`` = sqrt(mean ``(pred − gt)²``).

Invalid predictions. The official protocol masks by the ground truth only, never by the prediction: a network
predicts everywhere. Our backbones mark unmatched pixels with 0 (invalid); under the official protocol such a
pixel simply counts with its prediction 0, i.e. with an error of ``gt``. That is the default here, so numbers
are comparable with the paper and a backbone cannot improve its score by refusing to answer. Pass
``only_predicted=True`` to score only pixels that also have a prediction (``pred > 0``) — report it together
with :func:`prediction_density`, never alone. Non-finite predictions (NaN, ±inf) are treated as 0 (invalid).

The official metrics have no maximum-disparity cut; ``max_disparity`` (off by default) additionally drops GT
pixels with ``gt >= max_disparity``, the convention of the stereo training code (PSMNet/AANet).

Frames: :class:`MetricsAccumulator` averages the per-image values over all frames (``average_by='image'``,
not a mean of sequence means); images without any valid GT pixel are skipped.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["METRIC_NAMES", "disparity_errors", "prediction_density", "valid_gt_mask", "MetricsAccumulator"]

METRIC_NAMES: tuple[str, ...] = ("1PE", "2PE", "3PE", "MAE", "RMSE")
"""The keys of every metrics dict, in print order."""

_THRESHOLDS = (("1PE", 1.0), ("2PE", 2.0), ("3PE", 3.0))


def _check_pair(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.ndim != 2 or gt.ndim != 2:
        raise ValueError(f"pred and gt must be (H, W) maps, got shapes {pred.shape} and {gt.shape}")
    if pred.shape != gt.shape:
        raise ValueError(f"pred shape {pred.shape} differs from gt shape {gt.shape}")
    if not (np.issubdtype(pred.dtype, np.number) and np.issubdtype(gt.dtype, np.number)):
        raise ValueError(f"pred and gt must be numeric, got {pred.dtype} and {gt.dtype}")
    return pred, gt


def valid_gt_mask(gt: np.ndarray, max_disparity: float | None = None) -> np.ndarray:
    """The pixels a ground truth scores: finite and ``> 0`` (and ``< max_disparity`` when given)."""
    mask = np.isfinite(gt) & (gt > 0)
    if max_disparity is not None:
        if not max_disparity > 0:
            raise ValueError(f"max_disparity must be positive or None, got {max_disparity!r}")
        mask &= gt < max_disparity
    return mask


def disparity_errors(pred, gt, *, max_disparity: float | None = None, only_predicted: bool = False) -> dict:
    """Errors of one disparity map against its ground truth.

    Args:
        pred: (H, W) predicted disparity (any float/int dtype; 0 = invalid, scored as 0 unless ``only_predicted``).
        gt: (H, W) ground-truth disparity, ``gt > 0`` marks valid pixels.
        max_disparity: if given, also ignore GT pixels with ``gt >= max_disparity`` (off in the official protocol).
        only_predicted: score only pixels with ``pred > 0`` as well (not the official protocol).

    Returns:
        ``{"1PE", "2PE", "3PE", "MAE", "RMSE"}`` as floats (xPE in percent). All values are NaN when no pixel is
        scored (such an image is skipped by :class:`MetricsAccumulator`).
    """
    pred, gt = _check_pair(pred, gt)
    mask = valid_gt_mask(gt, max_disparity)
    p = np.where(np.isfinite(pred), pred, 0).astype(np.float64)
    if only_predicted:
        mask &= p > 0
    n = int(np.count_nonzero(mask))
    if n == 0:
        return {name: math.nan for name in METRIC_NAMES}
    err = np.abs(p[mask] - gt[mask].astype(np.float64))
    out = {name: 100.0 * float(np.count_nonzero(err > thr)) / n for name, thr in _THRESHOLDS}
    out["MAE"] = float(err.mean())
    out["RMSE"] = float(np.sqrt(np.mean(err * err)))
    return out


def prediction_density(pred, gt=None) -> float:
    """Percentage of pixels with a valid prediction (``pred > 0``, finite); over valid GT pixels if ``gt`` given."""
    pred = np.asarray(pred)
    valid = np.isfinite(pred) & (pred > 0)
    if gt is not None:
        pred, gt = _check_pair(pred, gt)
        mask = valid_gt_mask(gt)
        n = int(np.count_nonzero(mask))
        return math.nan if n == 0 else 100.0 * float(np.count_nonzero(valid & mask)) / n
    return 100.0 * float(np.count_nonzero(valid)) / max(valid.size, 1)


class MetricsAccumulator:
    """Mean of per-image metrics over frames (official ``average_by='image'``).

    Example::

        acc = MetricsAccumulator()
        for pred, gt in frames:
            acc.add(pred, gt)
        means, count = acc.result()
    """

    def __init__(self, *, max_disparity: float | None = None, only_predicted: bool = False):
        self.max_disparity = max_disparity
        self.only_predicted = only_predicted
        self._sums = {name: 0.0 for name in METRIC_NAMES}
        self._count = 0
        self.skipped = 0
        """Frames without any scored pixel (not counted in the mean)."""

    def add(self, pred, gt) -> bool:
        """Score one frame; returns False (and counts it in ``skipped``) if it has no valid GT pixel."""
        errors = disparity_errors(pred, gt, max_disparity=self.max_disparity, only_predicted=self.only_predicted)
        return self.add_errors(errors)

    def add_errors(self, errors: dict) -> bool:
        """Add an already computed per-image metrics dict (NaN values = a frame without valid GT: skipped)."""
        missing = [name for name in METRIC_NAMES if name not in errors]
        if missing:
            raise ValueError(f"metrics dict lacks {', '.join(missing)}")
        if any(math.isnan(float(errors[name])) for name in METRIC_NAMES):
            self.skipped += 1
            return False
        for name in METRIC_NAMES:
            self._sums[name] += float(errors[name])
        self._count += 1
        return True

    @property
    def count(self) -> int:
        """Number of frames in the mean."""
        return self._count

    def mean(self) -> dict:
        """Mean of each metric over the counted frames (NaN for every key when no frame was counted)."""
        if self._count == 0:
            return {name: math.nan for name in METRIC_NAMES}
        return {name: self._sums[name] / self._count for name in METRIC_NAMES}

    def result(self) -> tuple[dict, int]:
        """``(mean dict, number of frames counted)``."""
        return self.mean(), self._count
