"""Correlation cost volumes and soft-argmax disparity estimation (spec B1 steps 3 and 5); no parameters."""
from __future__ import annotations

import torch


def correlation_volume(left: torch.Tensor, right: torch.Tensor, num_disparities: int) -> torch.Tensor:
    """``cost[b, d, y, x] = mean_c left[b, c, y, x] · right[b, c, y, x − d]`` for ``x ≥ d``, else 0.

    Args:
        left, right: ``B×C×h×w`` feature maps of the two views.
        num_disparities: number of candidates D (0 … D−1, in pixels of this scale).
    Returns:
        ``B×D×h×w`` similarity volume (higher = better match).
    """
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"left/right features must be equal B×C×h×w, got {tuple(left.shape)}, {tuple(right.shape)}")
    b, _, h, w = left.shape
    volume = left.new_zeros(b, num_disparities, h, w)
    for d in range(min(num_disparities, w)):
        if d == 0:
            volume[:, 0] = (left * right).mean(dim=1)
        else:
            volume[:, d, :, d:] = (left[..., d:] * right[..., :-d]).mean(dim=1)
    return volume


def soft_argmax_disparity(volume: torch.Tensor) -> torch.Tensor:
    """Softmax over the candidate axis of a similarity volume ``B×D×h×w``, expected candidate ``B×h×w``."""
    prob = torch.softmax(volume, dim=1)
    candidates = torch.arange(volume.shape[1], device=volume.device, dtype=prob.dtype).view(1, -1, 1, 1)
    return (prob * candidates).sum(dim=1)
