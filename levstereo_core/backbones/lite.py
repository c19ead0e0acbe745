"""``lite``: the compact learned backbone for real time (``levstereo_core.backbones.nn.lite_net.LiteStereoNet``).

``create(**config)`` builds a :class:`LiteBackbone` from :class:`LiteConfig` fields. Weights:

* ``checkpoint=PATH`` — a file written by ``levstereo train --backbone lite`` (any ``.pth`` of its output);
* otherwise the **shipped** weights of ``levstereo_core/models/lite/`` for the configured representation:
  ``weights`` picks the model — ``baseline`` (trained without fusion), ``bth`` / ``vsh`` (retrained with that
  fusion, the paper's retrained protocol), ``auto`` (the model retrained with ``fusion_method`` when one is
  shipped, else the baseline), ``none`` (seeded untrained weights, for tests and training from scratch).
  ``width = half`` selects the half-width network and its weights (``<representation>_<variant>_half.pth``).

A checkpoint is refused with :class:`~levstereo_core.backbones.checkpoint.CheckpointError` when it was written
for another network, representation, input channels, disparity range, network width or in-network fusion. The
shipped weights are simulator-trained (docs/training.md says how they were made and how to train on DSEC / M3ED).

Inference (:meth:`LiteBackbone.predict`): ``(C, H, W)`` float32 stacks are zero-padded on the top and right to
multiples of 8, run under ``torch.inference_mode()`` and cropped back to ``(H, W)`` float32 (0 = invalid).
With ``compile`` set it runs through ``torch.compile``, compiled once per input size (:meth:`LiteBackbone.prepare`
does it ahead of the first pair); a failed compile is logged and the network runs uncompiled.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from levstereo_core.backbones.checkpoint import Checkpoint, CheckpointError, load_checkpoint, load_into, save_checkpoint
from levstereo_core.backbones.pair_inputs import hint_tensor as hints_to_tensor
from levstereo_core.backbones.pair_inputs import pair_tensors, valid_disparity
from levstereo_core.backbones.secff import REPRESENTATION_CHANNELS, REPRESENTATIONS, pad_top_right, padding_for, resolve_device
from levstereo_core.config import ConfigError, from_mapping, param
from levstereo_core.backbones.nn.lite_net import LITE_FUSIONS, LITE_WIDTHS, PYRAMID_WEIGHTS, SIZE_MULTIPLE, LiteStereoNet

NETWORK_NAME = "lite"
MODELS_DIR = Path(__file__).resolve().parent.parent / "models" / "lite"
"""Shipped weights: ``<representation>_<variant>.pth`` and ``provenance.json`` (how each was made)."""
SHIPPED_VARIANTS = ("baseline", "bth", "vsh")
LOG = logging.getLogger("levstereo.lite")
WEIGHT_CHOICES = ("auto",) + SHIPPED_VARIANTS + ("none",)


@dataclass(frozen=True)
class LiteConfig:
    """Configuration of the lite backbone."""

    representation: str = param("mdes", "event representation of the input stacks", choices=REPRESENTATIONS)
    in_channels: int = param(0, "channels of the input stacks; 0 = the representation's standard count")
    max_disparity: int = param(192, "disparity range at full resolution (multiple of 8)")
    checkpoint: str = param("", "weights file from `levstereo train --backbone lite`; empty = the shipped weights "
                            "selected by `weights`")
    weights: str = param("auto", "shipped weights when no checkpoint is given: baseline (trained without fusion), "
                         "bth / vsh (retrained with that fusion), auto (retrained with fusion_method if shipped, "
                         "else baseline), none (seeded untrained)", choices=WEIGHT_CHOICES)
    fusion_method: str = param("none", "fusion method of the requests, used only by weights = auto to pick the "
                               "retrained model")
    fusion: str = param("none", "LiDAR fusion inside the network", choices=LITE_FUSIONS)
    width: str = param("full", "network width: full, or half (half the channels: faster, less accurate; "
                       "docs/lite.md)", choices=tuple(LITE_WIDTHS))
    device: str = param("auto", "torch device: auto (CUDA when available), cpu, cuda or cuda:N")
    num_threads: int = param(0, "torch CPU threads (torch.set_num_threads, process-wide); 0 = leave as is")
    compile: bool = param(False, "run predict through torch.compile (inductor: needs a C++ compiler on CPU, triton "
                          "on CUDA); the first pair of each new size compiles (seconds), a failed compile logs a "
                          "warning and predict runs the network uncompiled")
    guided_k: float = param(10.0, "Guided modulation peak k")
    guided_c: float = param(0.1, "Guided modulation width c (full-resolution pixels)")
    seed: int = param(0, "seed of the initial weights when weights = none")


def shipped_name(representation: str, variant: str, width: str = "full") -> str:
    """The name of a shipped model (its file name without ``.pth`` and its key in ``provenance.json``)."""
    return f"{representation}_{variant}" + ("" if width == "full" else f"_{width}")


def shipped_path(representation: str, variant: str, width: str = "full") -> Path:
    """Where the shipped model ``variant`` of ``representation`` at ``width`` lives (it may not exist)."""
    return MODELS_DIR / f"{shipped_name(representation, variant, width)}.pth"


def shipped_models(width: str = "full") -> dict[str, list[str]]:
    """Representation → the shipped variants present on disk at ``width``."""
    found: dict[str, list[str]] = {}
    for rep in REPRESENTATIONS:
        variants = [v for v in SHIPPED_VARIANTS if shipped_path(rep, v, width).is_file()]
        if variants:
            found[rep] = variants
    return found


def provenance() -> dict:
    """The shipped models' provenance (data seeds, settings, commit, validation metrics), ``{}`` if none."""
    path = MODELS_DIR / "provenance.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def select_weights(config: LiteConfig) -> Path | None:
    """The weights file the configuration asks for (None = seeded init); :class:`CheckpointError` if missing."""
    if config.checkpoint:
        return Path(config.checkpoint)
    if config.weights == "none":
        return None
    variant = config.weights
    if variant == "auto":
        wanted = "bth" if config.fusion_method in ("bth", "bth_single") else config.fusion_method
        variant = wanted if shipped_path(config.representation, wanted, config.width).is_file() else "baseline"
    path = shipped_path(config.representation, variant, config.width)
    if not path.is_file():
        have = shipped_models(config.width)
        listing = ", ".join(f"{r}: {'/'.join(v)}" for r, v in have.items()) or "none"
        raise CheckpointError(f"no shipped lite weights {path.name} for representation {config.representation!r} "
                              f"at width {config.width!r} (shipped at that width: {listing}); train them with "
                              "scripts/train_models.sh, pass lite.checkpoint, or use the classical backbone")
    return path


class LiteBackbone:
    """The lite network as a backbone: ``predict`` for one stereo pair, ``forward`` for training batches."""

    pyramid_weights = PYRAMID_WEIGHTS
    size_multiple = SIZE_MULTIPLE

    def __init__(self, config: LiteConfig):
        self.config = config
        if config.max_disparity <= 0 or config.max_disparity % SIZE_MULTIPLE:
            raise ConfigError(f"LiteConfig.max_disparity must be a positive multiple of {SIZE_MULTIPLE}, "
                              f"got {config.max_disparity}")
        if config.in_channels < 0 or config.num_threads < 0:
            raise ConfigError("LiteConfig.in_channels and num_threads must be >= 0")
        if config.guided_c <= 0:
            raise ConfigError(f"LiteConfig.guided_c must be positive, got {config.guided_c}")
        self.device = resolve_device(config.device)
        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        self.representation = config.representation
        self.max_disparity = config.max_disparity
        self.in_channels = config.in_channels or REPRESENTATION_CHANNELS[config.representation]
        self.weights_path = select_weights(config)
        self.checkpoint: Checkpoint | None = load_checkpoint(self.weights_path) if self.weights_path else None
        if self.checkpoint is not None:
            self._check_fits(self.checkpoint)
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the caller's RNG state
            torch.manual_seed(config.seed)
            network = LiteStereoNet(self.in_channels, config.max_disparity, config.fusion, config.guided_k,
                                    config.guided_c, concentration=config.representation == "concentration",
                                    width=config.width)
        if self.checkpoint is not None:
            load_into(network, self.checkpoint)
        self.network = network.to(self.device).eval()
        self._compiled: torch.nn.Module | None = None  # built at the first compiled predict
        self.compile_failed = False

    @property
    def trained_with(self) -> str | None:
        """The fusion strategy the loaded weights were trained with (None: untrained or unknown)."""
        meta = (self.checkpoint.levstereo or {}) if self.checkpoint is not None else {}
        return (meta.get("training") or {}).get("fusion")

    def _check_fits(self, ckpt: Checkpoint) -> None:
        meta = ckpt.levstereo or {}
        where = ckpt.path
        if meta.get("network") != NETWORK_NAME:
            raise CheckpointError(f"{where} holds {meta.get('network') or 'secff / unknown'} weights, not a lite "
                                  "network (use the matching backbone)")
        # Guided has no weights: any model takes it; a Concat model has the LiDAR input channel, others do not
        lidar = lambda fusion: None if fusion is None else ("LiDAR input" if "concat" in fusion else "no LiDAR input")  # noqa: E731
        checks = [("representation", ckpt.representation, self.representation),
                  ("input channels", meta.get("in_channels"), self.in_channels),
                  ("max disparity", meta.get("max_disparity"), self.max_disparity),
                  ("network width", meta.get("width", "full"), self.config.width),
                  ("in-network fusion", lidar(meta.get("fusion")), lidar(self.config.fusion))]
        for what, have, want in checks:
            if have is not None and have != want:
                raise CheckpointError(f"{where} was trained with {what} {have!r}, the backbone is configured for "
                                      f"{want!r}")

    has_concentration_net = property(lambda self: bool(self.network.uses_concentration))

    # -- training-level API -------------------------------------------------------------------------------
    def forward(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None = None, *,
                module: torch.nn.Module | None = None) -> list[torch.Tensor]:
        """``B×C×H×W`` stacks (H, W multiples of 8), optional ``B×1×H×W`` hints → ``[d8, d4, d]``; ``module``:
        run this wrapper of :attr:`network` instead (DistributedDataParallel in training)."""
        left, right = left.to(self.device), right.to(self.device)
        hints = None if hints is None else hints.to(self.device)
        return (self.network if module is None else module)(left, right, hints)

    def parameter_groups(self, learning_rate: float) -> list[dict]:
        return [{"params": list(self.network.parameters()), "lr": learning_rate}]

    def train(self, mode: bool = True) -> "LiteBackbone":
        self.network.train(mode)
        return self

    def eval(self) -> "LiteBackbone":
        return self.train(False)

    def save(self, path, **kwargs) -> Path:
        """Write the current weights (``save_checkpoint`` layout, ``levstereo.network = "lite"``)."""
        meta = {"network": NETWORK_NAME, "fusion": self.config.fusion, "in_channels": self.in_channels,
                "max_disparity": self.max_disparity, "width": self.config.width, "guided_k": self.config.guided_k,
                "guided_c": self.config.guided_c}
        meta.update(kwargs.pop("levstereo", {}) or {})
        return save_checkpoint(path, self.network, representation=self.representation, levstereo=meta,
                               official_layout=False, **kwargs)

    # -- inference API ------------------------------------------------------------------------------------
    def predict(self, left_stack: np.ndarray, right_stack: np.ndarray, hints: np.ndarray | None = None) -> np.ndarray:
        """Disparity of one stereo pair: ``(C, H, W)`` stacks (+ ``(H, W)`` hints for guided / concat) →
        ``(H, W)`` float32 pixels, 0 = invalid."""
        left, right, h, w = pair_tensors(left_stack, right_stack, (self.in_channels,),
                                         f"{self.representation!r} lite")
        top, right_pad = padding_for(h, w, SIZE_MULTIPLE)
        hint_tensor = None
        if hints is not None and self.config.fusion != "none":
            hint_tensor = pad_top_right(hints_to_tensor(hints, h, w), top, right_pad)
        left = pad_top_right(left[None], top, right_pad)
        right = pad_top_right(right[None], top, right_pad)
        with torch.inference_mode():
            was_training = self.network.training
            self.network.eval()
            try:
                disparity = self._infer(left, right, hint_tensor)[0, top:top + h, :w].float().cpu().numpy()
            finally:
                self.network.train(was_training)
        return valid_disparity(disparity)

    @property
    def compiled(self) -> bool:
        """Whether ``predict`` runs the compiled network (``compile`` set and no compile failure)."""
        return self.config.compile and not self.compile_failed

    def _infer(self, left: torch.Tensor, right: torch.Tensor, hints: torch.Tensor | None) -> torch.Tensor:
        """The full-resolution disparity batch, through the compiled network when :attr:`compiled`."""
        if not self.compiled:
            return self.forward(left, right, hints)[-1]
        if self._compiled is None:
            # one graph per input size (dynamic=False): sizes are fixed per camera, and static shapes run faster
            self._compiled = torch.compile(self.network, dynamic=False)
        try:
            return self.forward(left, right, hints, module=self._compiled)[-1]
        except Exception as exc:
            disparity = self.forward(left, right, hints)[-1]  # an error of the input itself raises here again
            self.compile_failed = True
            LOG.warning(f"torch.compile of the lite network failed, predict runs it uncompiled: {exc!r}")
            return disparity

    def prepare(self, height: int, width: int) -> None:
        """Get ready for ``height × width`` pairs before the first one arrives: with ``compile`` set, a predict on
        empty stacks compiles the network for that size, with and without hints when the network takes them (a
        request without a scan has none); a no-op otherwise."""
        if not self.compiled:
            return
        empty = np.zeros((self.in_channels, height, width), np.float32)
        self.predict(empty, empty)
        if self.config.fusion != "none":
            self.predict(empty, empty, np.zeros((height, width), np.float32))


CONFIG_TYPE = LiteConfig


def create(**config) -> LiteBackbone:
    """Build the backbone from :class:`LiteConfig` field values (unknown fields are an error)."""
    return LiteBackbone(from_mapping(LiteConfig, config))
