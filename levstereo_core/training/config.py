"""``TrainConfig``: every setting of ``levstereo train``, defaults = the paper's training protocol.

Protocol (docs/spec/representations_backbone.md §C, docs/spec/official_code.md §7): 25 epochs, batch 4, Adam
β = (0.9, 0.999), weight decay 1e-4, learning rate 5e-4 (offset convs of the deformable layers at 0.1 ×),
``CosineAnnealingWarmupRestarts(first_cycle_steps=100, warmup_steps=3, lr_ratio=1e-4)`` stepped once per epoch,
random 432×576 crops (same window for both views, GT and hints) then a vertical flip with p = 0.5, max
disparity 192, the multi-scale L1 loss of eventvppstereo (docs/spec/representations_backbone.md §B2), SBN windows of 500
000 events.

Note on the schedule: with the official settings and 25 epochs the learning rate only decays to ≈0.88 × lr
(the cycle is 100 epochs long), and epoch 0 of the warm-up runs at lr × 1e-4. Set ``cycle_epochs`` to the
number of epochs for a full cosine decay, ``warmup_epochs`` 0 to skip the warm-up, and ``schedule_unit="step"``
to move the learning rate every step instead of every epoch (smoother for short runs).
"""
from __future__ import annotations

from dataclasses import dataclass

from levstereo_core.config import ConfigError, field_specs, param
from levstereo_core.backbones.nn.lite_net import LITE_WIDTHS
from levstereo_core.pipeline import REPRESENTATION_NAMES, network_fusion  # noqa: F401 (re-exported)

TRAIN_FUSIONS = ("none", "guided", "concat", "guided_concat", "vsh", "bth", "bth_single")
"""Fusion strategies applied during training. ``bth`` / ``bth_single`` act on the event streams inside the data
loader, ``vsh`` on the stacks, ``guided`` / ``concat`` / ``guided_concat`` inside the network (which is built with
the matching LiDAR hooks)."""



TRAIN_BACKBONES = ("secff", "lite")
"""The learned backbones ``levstereo train`` can train."""


def size_multiple(representation: str, backbone: str = "secff") -> int:
    """Crops must be multiples of this: secff 12 for the FPN, 24 with the Concentration U-Net
    (docs/spec/representations_backbone.md §B1); lite 8."""
    if backbone == "lite":
        return 8
    return 24 if representation == "concentration" else 12


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (defaults: the paper's protocol, see the module docstring)."""

    backbone: str = param("secff", "network to train: secff (the paper's SE-CFF) or lite (compact, real time)",
                          choices=TRAIN_BACKBONES)
    representation: str = param("mdes", "event representation fed to the network", choices=REPRESENTATION_NAMES)
    fusion: str = param("none", "fusion strategy applied during training", choices=TRAIN_FUSIONS)
    epochs: int = param(25, "number of epochs (paper: 25)")
    batch_size: int = param(4, "frames per gradient step (paper: 4; incomplete last batches are dropped)")
    learning_rate: float = param(5e-4, "peak Adam learning rate (paper: 5e-4; offset convs get 0.1 x)")
    beta1: float = param(0.9, "Adam beta1")
    beta2: float = param(0.999, "Adam beta2")
    weight_decay: float = param(1e-4, "Adam weight decay (paper: 1e-4)")
    warmup_epochs: float = param(3.0, "linear warm-up from min_lr_ratio x lr (official warmup_steps 3)")
    cycle_epochs: float = param(100.0, "cosine cycle length incl. warm-up (official first_cycle_steps 100)")
    min_lr_ratio: float = param(1e-4, "learning rate floor as a fraction of the peak (official lr_ratio 1e-4)")
    schedule_unit: str = param("epoch", "move the learning rate once per epoch (official) or every step",
                               choices=("epoch", "step"))
    crop_height: int = param(432, "random crop height (multiple of 12; 24 for concentration)")
    crop_width: int = param(576, "random crop width (multiple of 12; 24 for concentration)")
    vertical_flip: float = param(0.5, "probability of a vertical flip of a training sample (paper: 0.5)")
    max_disparity: int = param(192, "disparity range of the network (multiple of 12)")
    loss: str = param("l1", "per-pixel loss: l1 (eventvppstereo) or smooth_l1 (SE-CFF)", choices=("l1", "smooth_l1"))
    num_events: int = param(500_000, "SBN: events per camera and frame (paper: 500 000)")
    num_workers: int = param(4, "data loader worker processes (0 = prepare frames in the training process)")
    seed: int = param(42, "seed of the initial weights, shuffling, crops, flips and hallucination patterns")
    device: str = param("auto", "torch device: auto (CUDA when available), cpu, cuda or cuda:N")
    num_threads: int = param(0, "torch CPU threads (process-wide); 0 = leave as is")
    checkpoint_every: int = param(1, "write a resumable checkpoint every this many epochs (and after the last)")
    keep_checkpoints: int = param(0, "keep only the newest this many epoch checkpoints; 0 = keep all")
    validate_every: int = param(1, "validate every this many epochs (and after the last); 0 = never")
    validate_untrained: bool = param(True, "also validate the initial weights before training (epoch 0)")
    max_steps_per_epoch: int = param(0, "stop an epoch after this many steps; 0 = the whole training set")
    log_every: int = param(10, "print the running loss every this many steps")
    init_checkpoint: str = param("", "start from these weights (e.g. a baseline .pth); empty = seeded init")
    init_other_representation: bool = param(False, "accept initial weights trained on another representation with "
                                            "the same input channel count (transfer, e.g. mdes → voxelgrid)")
    lite_width: str = param("full", "lite network width (lite only): full, or half (half the channels); a half run "
                            "may start from full-width weights (--init-checkpoint): they are narrowed to its width",
                            choices=tuple(LITE_WIDTHS))

    def __post_init__(self) -> None:
        for name, _typ, _default, _description, choices in field_specs(TrainConfig):
            if choices is not None and getattr(self, name) not in choices:
                raise ConfigError(f"TrainConfig.{name}: {getattr(self, name)!r} is not one of {', '.join(choices)}")
        positive = ("epochs", "batch_size", "crop_height", "crop_width", "num_events", "checkpoint_every",
                    "log_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_workers", "num_threads", "keep_checkpoints", "validate_every", "max_steps_per_epoch"):
            if getattr(self, name) < 0:
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ConfigError(f"TrainConfig.learning_rate must be positive, got {self.learning_rate}")
        if not (0 <= self.beta1 < 1 and 0 <= self.beta2 < 1):
            raise ConfigError(f"TrainConfig betas must lie in [0, 1), got ({self.beta1}, {self.beta2})")
        if self.weight_decay < 0:
            raise ConfigError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if not 0 < self.min_lr_ratio <= 1:
            raise ConfigError(f"TrainConfig.min_lr_ratio must lie in (0, 1], got {self.min_lr_ratio}")
        if self.warmup_epochs < 0 or not self.cycle_epochs > self.warmup_epochs:
            raise ConfigError(
                f"TrainConfig needs 0 <= warmup_epochs < cycle_epochs, got {self.warmup_epochs} and {self.cycle_epochs}"
            )
        if not 0 <= self.vertical_flip <= 1:
            raise ConfigError(f"TrainConfig.vertical_flip is a probability, got {self.vertical_flip}")
        if self.lite_width != "full" and self.backbone != "lite":
            raise ConfigError(f"TrainConfig.lite_width {self.lite_width!r} applies to the lite backbone only")
        disparity_multiple = 8 if self.backbone == "lite" else 12
        if self.max_disparity <= 0 or self.max_disparity % disparity_multiple:
            raise ConfigError(f"TrainConfig.max_disparity must be a positive multiple of {disparity_multiple} for "
                              f"{self.backbone}, got {self.max_disparity}")
        m = size_multiple(self.representation, self.backbone)
        if self.crop_height % m or self.crop_width % m:
            raise ConfigError(
                f"TrainConfig crop {self.crop_height}x{self.crop_width} must be a multiple of {m} in both sides "
                f"for the {self.representation!r} network"
            )

    @property
    def network_fusion(self) -> str:
        """``fusion`` of the secff network trained with this strategy."""
        return network_fusion(self.fusion)

    @property
    def size_multiple(self) -> int:
        return size_multiple(self.representation, self.backbone)
