"""``LiteStereoNet``: a compact stereo network for CPU real time (the ``lite`` backbone), pure torch.

Design (docs/lite.md has the reasoning and the measurements): the expensive work runs at 1/8 and 1/4 of the
input resolution, never at full resolution.

1. Input scaling: every channel of each stack is divided by its root mean square over the image, so the eight
   representations (counts, timestamps, normalised voxels …) reach the first layer at one scale.
2. Feature tower shared by both views (both run as one batch): three stride-2 3×3 convolutions
   (C → 16 → 24 → 32 channels, 1/2 → 1/4 → 1/8) with residual blocks at 1/4 and 1/8. These are the channel
   counts of the default width, ``full``; ``half`` halves every one of them (:data:`LITE_WIDTHS`).
3. Cosine-similarity volume at 1/8 over ``max_disparity / 8`` candidates (24 for 192 px) times a learned
   temperature (10 at start), optionally modulated around the LiDAR hints (Guided), aggregated by 2D
   convolutions over ``[volume, left features]`` with dilated residual blocks, soft-argmax → disparity at 1/8.
   The temperature makes the soft-argmax peaked from the first step, and the heads that add to the volume, to
   the disparity and to the upsampling weights start at zero (the network starts as a matcher followed by a
   smooth upsampling); both make training several times faster (docs/lite.md).
4. Refinement at 1/4 (StereoNet-style residual, edge-aware): the 1/8 disparity upsampled, the right 1/4 features
   warped by it, ``[left features, left − warped right, disparity]`` → dilated convolutions → a residual
   disparity and a convex-upsampling mask (RAFT): each full-resolution pixel is a learned convex combination of
   the 3×3 neighbourhood of its 1/4 cell, which keeps disparity edges sharp at almost no cost.
5. Concat: the sparse LiDAR disparity (left view; warped to the right view for the right tower) is one more
   input channel of the tower.

``forward`` returns the pyramid ``[d8, d4, d_full]`` (each in its own pixel units), trained with
``levstereo_core.backbones.nn.loss.multiscale_disparity_loss`` and :data:`PYRAMID_WEIGHTS`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from levstereo_core.fusion.guided import modulate_cost_volume
from levstereo_core.backbones.nn.concentration import ConcentrationNet
from levstereo_core.backbones.nn.cost import correlation_volume, soft_argmax_disparity

LITE_FUSIONS = ("none", "guided", "concat", "guided_concat")
PYRAMID_WEIGHTS = (0.5, 0.7, 1.0)
SIZE_MULTIPLE = 8
INITIAL_TEMPERATURE = 10.0  # cosine similarities × 10: a peaked soft-argmax from the first step
HINT_SCALE = 1.0 / 32.0  # Concat input channel: disparity / 32 px keeps it near the scaled stacks' range


class LiteWidths(NamedTuple):
    """Channel counts of the network: the feature tower at 1/2, 1/4 and 1/8 resolution, the cost aggregation
    and the 1/4 refinement."""

    half_res: int
    quarter_res: int
    eighth_res: int
    aggregation: int
    refinement: int


# "half" has half the channels everywhere, about a quarter of the arithmetic (docs/lite.md has its speed and accuracy)
LITE_WIDTHS = {"full": LiteWidths(16, 24, 32, 48, 24), "half": LiteWidths(8, 12, 16, 24, 12)}


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation)]
    if relu:
        layers.append(nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` in channels-last layout. Every convolution input is: oneDNN's small-channel 3×3 kernels are faster on it
    than on NCHW (docs/lite.md has the measurements), and concatenations and ``grid_sample`` return NCHW."""
    return x.contiguous(memory_format=torch.channels_last)


def _zero_init(conv: nn.Conv2d) -> nn.Conv2d:
    """A head whose output starts at zero (residual heads: the identity at the start of training)."""
    nn.init.zeros_(conv.weight)
    nn.init.zeros_(conv.bias)
    return conv


def cosine_volume(left: torch.Tensor, right: torch.Tensor, num_candidates: int) -> torch.Tensor:
    """``B×D×h×w`` cosine similarity of the left features with the right ones at ``x − d`` (0 where ``x < d``)."""
    left, right = F.normalize(left, dim=1), F.normalize(right, dim=1)
    return correlation_volume(left, right, num_candidates) * left.shape[1]


class ResidualBlock(nn.Module):
    """Two 3×3 convolutions with a skip connection (same channels, optional dilation)."""

    def __init__(self, channels: int, dilation: int = 1):
        super().__init__()
        self.conv1 = _conv(channels, channels, dilation=dilation)
        self.conv2 = _conv(channels, channels, dilation=dilation, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x + self.conv2(self.conv1(x)), 0.1)


def channel_scales(x: torch.Tensor) -> torch.Tensor:
    """``B×C`` factors 1 / (root mean square over the image) of every channel (1 where a channel is empty)."""
    rms = torch.linalg.vector_norm(x, dim=(-2, -1)) / float(x.shape[-1] * x.shape[-2]) ** 0.5
    return torch.where(rms > 1e-6, 1.0 / rms.clamp(min=1e-6), torch.ones_like(rms))


class FeatureTower(nn.Module):
    """Stack → (1/4 features, 1/8 features)."""

    def __init__(self, in_channels: int, widths: "LiteWidths"):
        super().__init__()
        self.down2 = _conv(in_channels, widths.half_res, stride=2)
        self.down4 = _conv(widths.half_res, widths.quarter_res, stride=2)
        self.res4 = ResidualBlock(widths.quarter_res)
        self.down8 = _conv(widths.quarter_res, widths.eighth_res, stride=2)
        self.res8a = ResidualBlock(widths.eighth_res)
        self.res8b = ResidualBlock(widths.eighth_res)
        self.match8 = nn.Conv2d(widths.eighth_res, widths.eighth_res, 1)

    def stem(self, x: torch.Tensor, last_channel_fixed: bool) -> torch.Tensor:
        """First stride-2 convolution of one view's ``B×C×H×W`` stack, with each image's channels scaled to unit
        root mean square (:func:`channel_scales`; a last LiDAR channel is left as it is). At inference the scales
        are folded into the convolution weights, so the full-resolution stack is read once."""
        conv = self.down2[0]
        scales = channel_scales(x[:, :-1] if last_channel_fixed else x)
        if last_channel_fixed:
            scales = torch.cat([scales, torch.ones_like(scales[:, :1])], dim=1)
        if torch.is_grad_enabled() or x.shape[0] > 4:
            y = conv(channels_last(x * scales.view(x.shape[0], -1, 1, 1)))
        else:
            y = torch.cat([F.conv2d(channels_last(x[i:i + 1]), conv.weight * scales[i].view(1, -1, 1, 1),
                                    conv.bias, conv.stride, conv.padding, conv.dilation) for i in range(x.shape[0])])
        return self.down2[1](y)

    def forward(self, left2: torch.Tensor, right2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Both views' 1/2 stems → batched (1/4 features, 1/8 features, 1/8 matching features)."""
        x = channels_last(torch.cat([left2, right2], dim=0))
        f4 = self.res4(self.down4(x))
        f8 = self.res8b(self.res8a(self.down8(f4)))
        return f4, f8, self.match8(f8)


class CostAggregation(nn.Module):
    """``[correlation volume (D), left 1/8 features]`` → ``D`` matching logits."""

    def __init__(self, num_candidates: int, feature_channels: int, channels: int):
        super().__init__()
        self.inp = _conv(num_candidates + feature_channels, channels)
        self.blocks = nn.Sequential(ResidualBlock(channels, 1), ResidualBlock(channels, 2))
        self.out = _zero_init(nn.Conv2d(channels, num_candidates, 3, padding=1))

    def forward(self, volume: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return self.out(self.blocks(self.inp(channels_last(torch.cat([volume, features], dim=1))))) + volume


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Sample ``right`` (B×C×h×w) at ``x − d`` for every left pixel (bilinear, zeros outside)."""
    b, _, h, w = right.shape
    xs = torch.arange(w, device=right.device, dtype=right.dtype).view(1, 1, w).expand(b, h, w)
    ys = torch.arange(h, device=right.device, dtype=right.dtype).view(1, h, 1).expand(b, h, w)
    gx = 2.0 * (xs - disparity) / max(w - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(right, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class Refinement(nn.Module):
    """1/4 disparity + features → refined 1/4 disparity and the convex ×4 upsampling mask."""

    def __init__(self, feature_channels: int, channels: int):
        super().__init__()
        self.inp = _conv(2 * feature_channels + 1, channels)
        self.blocks = nn.Sequential(ResidualBlock(channels, 1), ResidualBlock(channels, 2))
        self.residual = _zero_init(nn.Conv2d(channels, 1, 3, padding=1))
        self.mask = _zero_init(nn.Conv2d(channels, 16 * 9, 1))

    def forward(self, disparity4: torch.Tensor, left4: torch.Tensor, right4: torch.Tensor):
        warped = warp_right_to_left(right4, disparity4)
        x = channels_last(torch.cat([left4, left4 - warped, disparity4.unsqueeze(1) / 8.0], dim=1))
        x = self.blocks(self.inp(x))
        refined = F.relu(disparity4 + self.residual(x).squeeze(1))
        return refined, self.mask(x) * 0.25


def convex_upsample(disparity: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """B×h×w disparity (own pixels) + B×(9·factor²)×h×w logits → B×(h·f)×(w·f) in full-resolution pixels.

    Channel ``k·f² + i·f + j`` of ``mask`` is the logit of neighbour ``k`` (3×3, row-major) for sub-pixel ``(i, j)``.
    Per 1/f cell the ``f²`` outputs are one ``1×9 @ 9×f²`` product, which reads a channels-last mask (the layout
    of the refinement's output) without a copy (docs/lite.md).
    """
    b, h, w = disparity.shape
    logits = mask.permute(0, 2, 3, 1).reshape(b * h * w, 9, factor * factor)
    weights = torch.softmax(logits, dim=1)
    patches = F.unfold(disparity.unsqueeze(1) * factor, kernel_size=3, padding=1)  # B×9×(h·w)
    up = torch.bmm(patches.transpose(1, 2).reshape(b * h * w, 1, 9), weights)  # (B·h·w)×1×f²
    return up.view(b, h, w, factor, factor).permute(0, 1, 3, 2, 4).reshape(b, h * factor, w * factor)




class LiteStereoNet(nn.Module):
    """The ``lite`` network.

    Args:
        in_channels: channels of the input stacks (12 MDES stack for ``concentration``).
        max_disparity: full-resolution disparity range (multiple of 8; 192).
        fusion: ``none``, ``guided`` (1/8 correlation volume modulated around the hints), ``concat`` (LiDAR as an
            input channel) or ``guided_concat``.
        guided_k, guided_c: Guided modulation parameters (paper: 10, 0.1).
        concentration: run a ConcentrationNet (12 → 1) first (the ``concentration`` representation).
        width: a key of :data:`LITE_WIDTHS`.
    """

    def __init__(self, in_channels: int, max_disparity: int = 192, fusion: str = "none", guided_k: float = 10.0,
                 guided_c: float = 0.1, concentration: bool = False, width: str = "full"):
        super().__init__()
        if fusion not in LITE_FUSIONS:
            raise ValueError(f"fusion must be one of {LITE_FUSIONS}, got {fusion!r}")
        if width not in LITE_WIDTHS:
            raise ValueError(f"width must be one of {tuple(LITE_WIDTHS)}, got {width!r}")
        if max_disparity <= 0 or max_disparity % SIZE_MULTIPLE:
            raise ValueError(f"max_disparity must be a positive multiple of {SIZE_MULTIPLE}, got {max_disparity}")
        self.in_channels = int(in_channels)
        self.max_disparity = int(max_disparity)
        self.fusion = fusion
        self.guided_k, self.guided_c = float(guided_k), float(guided_c)
        self.uses_concentration = bool(concentration)
        self.width = width
        self.lidar_input = fusion in ("concat", "guided_concat")
        if concentration:
            self.concentration_net = ConcentrationNet(in_channels, 32, "soft")
        tower_in = (1 if concentration else in_channels) + int(self.lidar_input)
        self.num_candidates = max_disparity // 8
        widths = LITE_WIDTHS[width]
        self.tower = FeatureTower(tower_in, widths)
        self.aggregation = CostAggregation(self.num_candidates, widths.eighth_res, widths.aggregation)
        self.refinement = Refinement(widths.quarter_res, widths.refinement)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(INITIAL_TEMPERATURE)))

    size_multiple = SIZE_MULTIPLE

    def forward(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None = None,
                right_hints: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Args:
            left, right: ``B×C×H×W`` stacks, H and W multiples of 8.
            hints: optional ``B×1×H×W`` sparse left disparity (0 = none), for Guided / Concat.
            right_hints: the hints warped to the right view (Concat; computed from ``hints`` when omitted).
        Returns:
            ``[d8 (B×H/8×W/8), d4 (B×H/4×W/4), d (B×H×W)]``, each in its own pixel units.
        """
        if left.shape != right.shape or left.dim() != 4:
            raise ValueError(f"left/right must be equal B×C×H×W, got {tuple(left.shape)}, {tuple(right.shape)}")
        h, w = left.shape[-2:]
        if h % SIZE_MULTIPLE or w % SIZE_MULTIPLE:
            raise ValueError(f"input {h}×{w} must have H and W multiples of {SIZE_MULTIPLE} (pad it)")
        if hints is not None:
            hints = hints.unsqueeze(1) if hints.dim() == 3 else hints
            hints = torch.where(torch.isfinite(hints) & (hints > 0), hints, torch.zeros_like(hints)).to(left.dtype)
        if self.uses_concentration:
            left, right = self.concentration_net(left), self.concentration_net(right)
        if self.lidar_input:
            if hints is None:
                hints = left.new_zeros(left.shape[0], 1, h, w)
            if right_hints is None:
                right_hints = warp_hints_to_right_torch(hints)
            # the hint channel is not rescaled: its constant HINT_SCALE keeps disparities comparable across frames
            left = torch.cat([left, hints * HINT_SCALE], dim=1)
            right = torch.cat([right, right_hints.to(left.dtype) * HINT_SCALE], dim=1)
        batch = left.shape[0]
        f4, f8, m8 = self.tower(self.tower.stem(left, self.lidar_input), self.tower.stem(right, self.lidar_input))
        left4, right4 = f4[:batch], f4[batch:]
        volume = cosine_volume(m8[:batch].contiguous(), m8[batch:].contiguous(), self.num_candidates)
        volume = volume * self.log_temperature.exp()
        if self.fusion in ("guided", "guided_concat") and hints is not None:
            volume = modulate_cost_volume(volume, hints, k=self.guided_k, c=self.guided_c)
        logits = self.aggregation(volume, f8[:batch])
        d8 = soft_argmax_disparity(logits)
        d4 = F.interpolate(d8.unsqueeze(1), scale_factor=2, mode="bilinear", align_corners=False).squeeze(1) * 2
        d4, mask = self.refinement(d4, left4, right4)
        full = convex_upsample(d4, mask, 4)
        return [d8, d4, full]


def warp_hints_to_right_torch(hints: torch.Tensor) -> torch.Tensor:
    """B×1×H×W left hints → the same disparities at ``x − d`` in the right view (nearest; larger d wins)."""
    b, _, h, w = hints.shape
    out = hints.new_zeros(b, h * w)
    flat = hints.view(b, h * w)
    xs = torch.arange(w, device=hints.device).view(1, 1, w).expand(b, h, w).reshape(b, -1)
    ys = torch.arange(h, device=hints.device).view(1, h, 1).expand(b, h, w).reshape(b, -1)
    target_x = xs - torch.round(flat).long()
    valid = (flat > 0) & (target_x >= 0)
    index = torch.where(valid, ys * w + target_x.clamp(min=0), torch.zeros_like(xs))
    out.scatter_reduce_(1, index, torch.where(valid, flat, torch.zeros_like(flat)), reduce="amax")
    return out.view(b, 1, h, w)


# The channel space each convolution reads (its input channels, in order) and writes, for narrowing a trained
# network to a smaller width; None is a segment whose channels do not depend on the width (the input stack, the
# correlation volume, the disparity, the heads' outputs). A space shared by several convolutions (a residual path)
# keeps the same channels in all of them.
_CHANNEL_PLAN = (
    ("tower.down2.0", (None,), "half"),
    ("tower.down4.0", ("half",), "quarter"),
    ("tower.res4.conv1.0", ("quarter",), "quarter.inner"),
    ("tower.res4.conv2.0", ("quarter.inner",), "quarter"),
    ("tower.down8.0", ("quarter",), "eighth"),
    ("tower.res8a.conv1.0", ("eighth",), "eighth.inner.a"),
    ("tower.res8a.conv2.0", ("eighth.inner.a",), "eighth"),
    ("tower.res8b.conv1.0", ("eighth",), "eighth.inner.b"),
    ("tower.res8b.conv2.0", ("eighth.inner.b",), "eighth"),
    ("tower.match8", ("eighth",), "match"),
    ("aggregation.inp.0", (None, "eighth"), "aggregation"),
    ("aggregation.blocks.0.conv1.0", ("aggregation",), "aggregation.inner.0"),
    ("aggregation.blocks.0.conv2.0", ("aggregation.inner.0",), "aggregation"),
    ("aggregation.blocks.1.conv1.0", ("aggregation",), "aggregation.inner.1"),
    ("aggregation.blocks.1.conv2.0", ("aggregation.inner.1",), "aggregation"),
    ("aggregation.out", ("aggregation",), None),
    ("refinement.inp.0", ("quarter", "quarter", None), "refinement"),
    ("refinement.blocks.0.conv1.0", ("refinement",), "refinement.inner.0"),
    ("refinement.blocks.0.conv2.0", ("refinement.inner.0",), "refinement"),
    ("refinement.blocks.1.conv1.0", ("refinement",), "refinement.inner.1"),
    ("refinement.blocks.1.conv2.0", ("refinement.inner.1",), "refinement"),
    ("refinement.residual", ("refinement",), None),
    ("refinement.mask", ("refinement",), None),
)


def narrowed_state_dict(state: dict[str, torch.Tensor], target: LiteStereoNet) -> dict[str, torch.Tensor]:
    """The weights of a trained lite network (``state``) narrowed to ``target``'s width, as a start for training
    it: every channel space keeps its channels of largest filter norm (summed over the convolutions that write
    it), and each convolution keeps the rows and columns of the kept channels. Other tensors are copied."""
    wanted = target.state_dict()
    sizes = {out: wanted[f"{name}.weight"].shape[0] for name, _, out in _CHANNEL_PLAN if out is not None}
    scores: dict[str, torch.Tensor] = {}
    for name, _, out in _CHANNEL_PLAN:
        if out is not None:
            norms = state[f"{name}.weight"].flatten(1).norm(dim=1)
            scores[out] = scores.get(out, 0) + norms
    kept = {space: torch.sort(torch.topk(score, sizes[space]).indices).values for space, score in scores.items()}
    narrowed = dict(state)
    for name, inputs, out in _CHANNEL_PLAN:
        weight, bias = state[f"{name}.weight"], state[f"{name}.bias"]
        rows = kept[out] if out is not None else torch.arange(weight.shape[0])
        fixed = weight.shape[1] - sum(scores[space].shape[0] for space in inputs if space is not None)
        columns, start = [], 0
        for space in inputs:
            width = fixed if space is None else scores[space].shape[0]
            columns.append(start + (torch.arange(width) if space is None else kept[space]))
            start += width
        narrowed[f"{name}.weight"] = weight[rows][:, torch.cat(columns)].clone()
        narrowed[f"{name}.bias"] = bias[rows].clone()
    return narrowed
