"""``secff``: the paper's learned backbone (SE-CFF network, pure torch) behind the common backbone interface.

``create(**config)`` builds a :class:`SECFFBackbone` from :class:`SECFFConfig` fields. Without a checkpoint the
weights are the official initialisation, seeded (useful for tests, timing and training from scratch); with
``checkpoint=path`` a published SE-CFF / eventvppstereo ``.pth`` (or one written by ``save_checkpoint``) is
loaded after checking that its representation, channels and fusion branch fit the configuration.

Inference: :meth:`SECFFBackbone.predict` takes ``(C, H, W)`` float32 numpy stacks, pads them on the top and right
with zeros to multiples of ``pad_multiple`` (DSEC 480×640 → 480×648, M3ED 720×1280 → 720×1296, as the official
evaluation), runs :meth:`SECFFBackbone.inference_network` (the same weights with BatchNorm folded into the
convolutions, channels-last tensors: ``levstereo_core.backbones.nn.fuse``) under ``torch.inference_mode()`` and crops the
full-resolution output back to ``(H, W)`` float32 (0 = invalid). Training: :meth:`SECFFBackbone.forward` is the
batched torch forward returning the disparity pyramid for ``levstereo_core.backbones.nn.loss.multiscale_disparity_loss``;
``network`` is the ``torch.nn.Module`` to optimise and checkpoint.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from levstereo_core.backbones.checkpoint import (
    LIDAR_SPARSE_CONV_PREFIX,
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    load_into,
    save_checkpoint,
)
from levstereo_core.backbones.pair_inputs import hint_tensor as hints_to_tensor
from levstereo_core.backbones.pair_inputs import pair_tensors, valid_disparity
from levstereo_core.config import ConfigError, from_mapping, param
from levstereo_core.backbones.nn.fuse import inference_copy
from levstereo_core.backbones.nn.stereo_net import FUSIONS, EventStereoMatchingNetwork

# Input channels of each stacked representation (docs/spec/representations_backbone.md §0 table). "concentration" is the
# 12-channel MDES stack, reduced to 1 channel inside the network by the learned ConcentrationNet.
REPRESENTATION_CHANNELS: dict[str, int] = {
    "histogram": 2,
    "mdes": 12,
    "concentration": 12,
    "voxelgrid": 12,
    "tore": 12,
    "timesurface": 12,
    "ergo12": 12,
    "tencode": 3,
}
REPRESENTATIONS = tuple(REPRESENTATION_CHANNELS)


@dataclass(frozen=True)
class SECFFConfig:
    """Configuration of the SE-CFF backbone (defaults: the paper's DSEC evaluation settings)."""

    representation: str = param("mdes", "event representation of the input stacks", choices=REPRESENTATIONS)
    in_channels: int = param(0, "channels of the input stacks; 0 = the representation's standard count")
    max_disparity: int = param(192, "disparity range at full resolution (multiple of 12)")
    checkpoint: str = param("", "SE-CFF / eventvppstereo .pth file; empty = untrained (seeded) weights")
    device: str = param("auto", "torch device: auto (CUDA when available), cpu, cuda or cuda:N")
    num_threads: int = param(0, "torch CPU threads (torch.set_num_threads, process-wide); 0 = leave as is")
    fusion: str = param("none", "LiDAR fusion inside the network", choices=FUSIONS)
    guided_k: float = param(10.0, "Guided modulation peak k")
    guided_c: float = param(0.1, "Guided modulation width c (full-resolution pixels)")
    pad_multiple: int = param(24, "pad H and W (top / right, zeros) to multiples of this; must be a multiple of 12")
    seed: int = param(0, "seed of the initial weights when no checkpoint is given")


def resolve_device(name: str) -> torch.device:
    """``"auto"`` → ``cuda`` when available else ``cpu``; otherwise the named device (checked)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"SECFFConfig.device: {name!r} is not a torch device ({exc})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"SECFFConfig.device: {name!r} requested but CUDA is not available")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"SECFFConfig.device: only cpu and cuda are supported, got {name!r}")
    return device


def padding_for(height: int, width: int, multiple: int) -> tuple[int, int]:
    """(top, right) zero padding that brings (height, width) up to multiples of ``multiple``."""
    return (-height) % multiple, (-width) % multiple


def pad_top_right(x: torch.Tensor, top: int, right: int) -> torch.Tensor:
    """Zero-pad the last two axes of ``x`` on the top and on the right (the official test-time ``Padding``)."""
    if top == 0 and right == 0:
        return x
    return F.pad(x, (0, right, top, 0))


class SECFFBackbone:
    """The SE-CFF network as a backbone: ``predict`` for one stereo pair, ``forward`` for batches.

    Attributes:
        config: the :class:`SECFFConfig`.
        network: the :class:`~levstereo_core.backbones.nn.stereo_net.EventStereoMatchingNetwork` (on :attr:`device`).
        in_channels: channels expected in the input stacks.
        max_disparity: disparity range (pixels).
        checkpoint: the :class:`~levstereo_core.backbones.checkpoint.Checkpoint` loaded, or ``None``.
    """

    def __init__(self, config: SECFFConfig):
        self.config = config
        if config.max_disparity <= 0 or config.max_disparity % 12:
            raise ConfigError(f"SECFFConfig.max_disparity must be a positive multiple of 12, got {config.max_disparity}")
        if config.in_channels < 0:
            raise ConfigError(f"SECFFConfig.in_channels must be >= 0, got {config.in_channels}")
        if config.num_threads < 0:
            raise ConfigError(f"SECFFConfig.num_threads must be >= 0, got {config.num_threads}")
        concentration = config.representation == "concentration"
        multiple_needed = 24 if concentration else 12
        if config.pad_multiple <= 0 or config.pad_multiple % multiple_needed:
            raise ConfigError(
                f"SECFFConfig.pad_multiple must be a positive multiple of {multiple_needed} for "
                f"{config.representation!r}, got {config.pad_multiple}"
            )
        if config.guided_c <= 0:
            raise ConfigError(f"SECFFConfig.guided_c must be positive, got {config.guided_c}")
        self.device = resolve_device(config.device)
        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        self.max_disparity = config.max_disparity
        self.representation = config.representation
        self.in_channels = config.in_channels or REPRESENTATION_CHANNELS[config.representation]

        self.checkpoint: Checkpoint | None = None
        ignore_missing: tuple[str, ...] = ()
        share_tap = False
        if config.checkpoint:
            self.checkpoint = load_checkpoint(config.checkpoint)
            ignore_missing, share_tap = self._check_checkpoint_fits(self.checkpoint, concentration)

        with torch.random.fork_rng(devices=[]):  # seeded init without touching the caller's RNG state
            torch.manual_seed(config.seed)
            network = EventStereoMatchingNetwork(
                in_channels=self.in_channels, concentration=concentration, max_disparity=config.max_disparity,
                fusion=config.fusion, guided_k=config.guided_k, guided_c=config.guided_c,
            )
        if share_tap:
            network.stereo_matching_net.feature_disp_pre.share_tap_conv = True
        if self.checkpoint is not None:
            load_into(network, self.checkpoint, ignore_missing_prefixes=ignore_missing)
        self.network = network.to(self.device).eval()
        self._inference_network: torch.nn.Module | None = None
        self._inference_key: tuple | None = None

    def _check_checkpoint_fits(self, ckpt: Checkpoint, concentration: bool) -> tuple[tuple[str, ...], bool]:
        cfg = self.config
        where = ckpt.path
        network = (ckpt.levstereo or {}).get("network", "secff")
        if network != "secff":
            raise CheckpointError(f"{where} holds {network!r} weights, not an SE-CFF network (use --backbone {network})")
        if ckpt.representation is not None and ckpt.representation != cfg.representation:
            raise CheckpointError(
                f"{where} was trained on the {ckpt.representation!r} representation but the backbone is configured "
                f"for {cfg.representation!r}"
            )
        if ckpt.uses_concentration != concentration:
            have = "has" if ckpt.uses_concentration else "has no"
            raise CheckpointError(f"{where} {have} a concentration net, which does not fit {cfg.representation!r}")
        if ckpt.in_channels is not None and ckpt.in_channels != self.in_channels:
            raise CheckpointError(
                f"{where} expects {ckpt.in_channels}-channel stacks, the configuration gives {self.in_channels} "
                "(set in_channels to match)"
            )
        if ckpt.max_disparity is not None and ckpt.max_disparity != cfg.max_disparity:
            raise CheckpointError(f"{where} was built for max disparity {ckpt.max_disparity}, not {cfg.max_disparity}")
        wants_lidar = cfg.fusion in ("concat", "guided_concat")
        if wants_lidar and not ckpt.lidar_input:
            raise CheckpointError(
                f"{where} has no Concat LiDAR branch (trained without lidarinput); fusion {cfg.fusion!r} needs one — "
                "use fusion 'none' or 'guided', or a lidarinput checkpoint"
            )
        if ckpt.lidar_input and not wants_lidar:
            raise CheckpointError(
                f"{where} contains the Concat LiDAR branch: use fusion 'concat' or 'guided_concat' with it"
            )
        if ckpt.lidar_input and not ckpt.has_registered_sparse_convs:
            # Upstream Concat checkpoints lack the sparse convs (never registered upstream, random at each
            # construction there): keep our seeded init for them and reproduce upstream's single shared tap conv.
            warnings.warn(
                f"{where}: upstream Concat checkpoint without sparse-conv weights (they were never trained "
                "upstream); using seeded random sparse convs and the shared tap conv, as the official code does",
                stacklevel=3,
            )
            return (LIDAR_SPARSE_CONV_PREFIX,), True
        return (), False

    @property
    def has_concentration_net(self) -> bool:
        """True for ``concentration``: the pipeline then hands over the 12-channel MDES stack, so the network's own
        (trained) ConcentrationNet runs instead of the representation module's separate one."""
        return bool(self.network.uses_concentration)

    # -- training-level API -------------------------------------------------------------------------------
    def forward(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None = None, *,
                module: torch.nn.Module | None = None) -> list[torch.Tensor]:
        """Batched forward: ``B×C×H×W`` stacks (H, W multiples of the network's need), optional ``B×1×H×W`` hints
        → pyramid ``[d12, d6, d3, r_half, r_full]``. Runs in whatever mode ``network`` is in (``train()`` for
        training); tensors are moved to :attr:`device`. For ``concentration`` the stacks may be the 12-channel
        MDES (the network's own ConcentrationNet runs, as in training) or already concentrated (1 channel).
        ``module``: run this wrapper of :attr:`network` instead (DistributedDataParallel in training)."""
        left, right = left.to(self.device), right.to(self.device)
        hints = None if hints is None else hints.to(self.device)
        concentrated = self.network.uses_concentration and left.dim() == 4 and left.shape[1] == 1 != self.in_channels
        return (self.network if module is None else module)(left, right, hints, concentrated=concentrated)

    def train(self, mode: bool = True) -> "SECFFBackbone":
        self.network.train(mode)
        return self

    def eval(self) -> "SECFFBackbone":
        return self.train(False)

    def save(self, path, **kwargs):
        """Write the current weights with :func:`~levstereo_core.backbones.checkpoint.save_checkpoint`."""
        meta = {"network": "secff", "fusion": self.config.fusion, "in_channels": self.in_channels,
                "max_disparity": self.max_disparity, "guided_k": self.config.guided_k,
                "guided_c": self.config.guided_c}
        meta.update(kwargs.pop("levstereo", {}) or {})
        return save_checkpoint(path, self.network, representation=self.representation, levstereo=meta, **kwargs)

    # -- inference API ------------------------------------------------------------------------------------
    def _weights_key(self) -> tuple:
        # in-place updates (optimizer steps, load_state_dict) bump a tensor's _version; replacing the network
        # or moving it changes the identities / storages
        tensors = list(self.network.parameters()) + list(self.network.buffers())
        return (id(self.network), tuple((t.data_ptr(), t._version) for t in tensors))

    def inference_network(self) -> torch.nn.Module:
        """The network as :meth:`predict` runs it: BatchNorm folded, channels-last (``levstereo_core.backbones.nn.fuse``).

        Rebuilt whenever a weight or statistic of :attr:`network` changed since the last call, so predictions
        made during training (validation) always use the current weights."""
        key = self._weights_key()
        if self._inference_network is None or key != self._inference_key:
            self._inference_network = inference_copy(self.network)
            self._inference_key = key
        return self._inference_network

    def predict(self, left_stack: np.ndarray, right_stack: np.ndarray, hints: np.ndarray | None = None) -> np.ndarray:
        """Disparity of one stereo pair.

        Args:
            left_stack, right_stack: ``(C, H, W)`` float32 stacks of the configured representation. For
                ``concentration`` either the 12-channel MDES stack — preferred: the network's own (checkpoint)
                ConcentrationNet reduces it — or an already concentrated ``(1, H, W)`` stack, which skips it.
            hints: optional ``(H, W)`` float32 LiDAR disparities (0, negative or non-finite = none); used by the
                Guided / Concat fusions, ignored with fusion ``"none"``.
        Returns:
            ``(H, W)`` float32 disparity in pixels; 0 = invalid.
        """
        accepted = (self.in_channels, 1) if self.network.uses_concentration else (self.in_channels,)
        left, right, h, w = pair_tensors(left_stack, right_stack, accepted, f"{self.representation!r} SE-CFF")
        hint_tensor = None if hints is None else hints_to_tensor(hints, h, w)
        top, right_pad = padding_for(h, w, self.config.pad_multiple)
        left = pad_top_right(left[None], top, right_pad)
        right = pad_top_right(right[None], top, right_pad)
        if hint_tensor is not None:
            hint_tensor = pad_top_right(hint_tensor, top, right_pad)

        network = self.inference_network()
        with torch.inference_mode():
            left, right = (x.to(self.device).contiguous(memory_format=torch.channels_last) for x in (left, right))
            hint_tensor = None if hint_tensor is None else hint_tensor.to(self.device)
            concentrated = network.uses_concentration and left.shape[1] == 1 != self.in_channels
            pyramid = network(left, right, hint_tensor, concentrated=concentrated)
            disparity = pyramid[-1][0, top:top + h, :w].float().cpu().numpy()
        return valid_disparity(disparity)


CONFIG_TYPE = SECFFConfig


def create(**config) -> SECFFBackbone:
    """Build the backbone from :class:`SECFFConfig` field values (unknown fields are an error)."""
    return SECFFBackbone(from_mapping(SECFFConfig, config))
