"""Training of the learned ``secff`` backbone with a fusion strategy applied during training (``levstereo train``).

* :mod:`~levstereo_core.training.config` — :class:`TrainConfig`, the paper-protocol defaults;
* :mod:`~levstereo_core.training.dataset` — :class:`TrainingFrames`: per GT frame the event windows and hints
  through ``FusionPipeline.prepare`` (BTH in the loader, VSH on the stacks), then random crop + vertical flip;
* :mod:`~levstereo_core.training.schedule` — the official warm-up + cosine learning-rate schedule;
* :mod:`~levstereo_core.training.loop` — :class:`Trainer`: Adam, multi-scale loss, validation, checkpoints, resume;
* :mod:`~levstereo_core.training.cli` — the ``levstereo train`` command.

Names are imported lazily, so ``levstereo --help`` does not pay for importing torch.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "TRAIN_FUSIONS": "config", "TrainConfig": "config", "network_fusion": "config",
    "TrainingDataError": "dataset", "TrainingFrames": "dataset", "collate": "dataset",
    "EpochRecord": "loop", "Trainer": "loop", "TrainingError": "loop", "TrainResult": "loop",
    "WarmupCosineSchedule": "schedule", "lr_factor": "schedule",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"levstereo_core.training.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'levstereo_core.training' has no attribute {name!r}")
