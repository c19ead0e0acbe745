"""The training loop of ``levstereo train``: Adam + warm-up/cosine schedule on the multi-scale loss, validation
with the official metrics, resumable checkpoints.

Output folder layout::

    OUT/config.json                 the TrainConfig of the run, the data it read, the device and process count
    OUT/train_log.jsonl             one JSON object per logged step and one per epoch (loss, lr, 1PE/2PE/MAE …)
    OUT/checkpoints/epoch_NNN.pth   after epoch NNN: weights + optimizer + scheduler + RNG state (resumable)
    OUT/last.pth                    a copy of the newest epoch checkpoint (what ``--resume`` reads by default)
    OUT/best.pth                    weights with the lowest validation 1PE so far (no optimizer state)
    OUT/final.pth                   weights after the last epoch (no optimizer state)

Every ``.pth`` is written by the backbone's ``save`` (``backbones.checkpoint.save_checkpoint``), so
``levstereo_core.backbones.load_checkpoint`` reads it and ``make_backbone("secff" | "lite", checkpoint=...)`` (or
``levstereo eval --backbone secff|lite --checkpoint ...``) evaluates it. Training state lives in the file's
``optimizer`` / ``scheduler`` entries and in ``levstereo["training"]`` (epochs done, step, torch RNG states,
history).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from levstereo_core.backbones import make_backbone
from levstereo_core.backbones.checkpoint import LIDAR_PREFIX, CheckpointError, load_checkpoint, load_into
from levstereo_core.config import to_mapping
from levstereo_core.evaluation.metrics import MetricsAccumulator
from levstereo_core.backbones.nn.lite_net import LITE_WIDTHS, narrowed_state_dict
from levstereo_core.backbones.nn.loss import DEFAULT_PYRAMID_WEIGHTS, multiscale_disparity_loss
from levstereo_core.pipeline import FusionConfig, RequestRejected
from levstereo_core.training.config import TrainConfig
from levstereo_core.training.dataset import TrainingDataError, TrainingFrames, collate, sample_seed
from levstereo_core.training.distributed import GlobalBatchSampler, from_environment
from levstereo_core.training.schedule import WarmupCosineSchedule

VALIDATION_METRICS = ("1PE", "2PE", "MAE")


class TrainingError(RuntimeError):
    """Training cannot start or go on (diverged loss, checkpoint that does not fit the run …)."""


@dataclass
class EpochRecord:
    """What one epoch did (``epoch`` is 1-based: the number of epochs completed after it; 0 = untrained)."""

    epoch: int
    steps: int = 0
    loss: float = math.nan  # mean training loss over the epoch's steps
    learning_rate: float = math.nan  # peak-group learning rate at the end of the epoch
    seconds: float = 0.0
    data_seconds: float = 0.0  # time spent waiting for batches
    empty_batches: int = 0  # batches whose frames all had no events
    lidar_fallbacks: int = 0  # samples whose scan was unusable (trained without fusion)
    validation: dict | None = None  # {"1PE", "2PE", "MAE", "frames"}

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainResult:
    epochs: list[EpochRecord] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    final_checkpoint: Path | None = None


def _default_log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class Trainer:
    """Trains a learned backbone (``config.backbone``: secff or lite) on frame sources with the configured fusion strategy.

    Args:
        config: the run's settings.
        train_sources: frame sources of the training data (``evaluation.sources.open_source``).
        out_dir: output folder (see the module docstring).
        val_sources: frame sources for validation (none: no validation).
        frame_range, val_frame_range: ``[start, stop)`` frame indices used from every training / validation source.
        fusion_config: base pipeline settings (slicing, BTH/VSH defaults stay the paper's).
        progress: show tqdm progress bars.
        log: receives one-line progress messages (default: stderr).
    """

    def __init__(self, config: TrainConfig, train_sources: Sequence, out_dir, *, val_sources: Sequence = (),
                 frame_range: tuple[int, int] | None = None, val_frame_range: tuple[int, int] | None = None,
                 fusion_config: FusionConfig | None = None, progress: bool = False,
                 log: Callable[[str], None] | None = _default_log):
        self.config = config
        self.out_dir = Path(out_dir)
        self.progress = progress
        self.dist = from_environment(config.device)
        self.log = (log or (lambda message: None)) if self.dist.is_main else (lambda message: None)
        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        self.dataset = TrainingFrames(train_sources, config, augment=True, frame_range=frame_range,
                                      fusion_config=fusion_config)
        if len(self.dataset) < config.batch_size:
            raise TrainingDataError(f"{len(self.dataset)} training frames are fewer than one batch of "
                                    f"{config.batch_size} (lower --batch-size or add data)")
        self.val_dataset = (TrainingFrames(val_sources, config, augment=False, frame_range=val_frame_range,
                                           fusion_config=fusion_config) if val_sources else None)
        extra = {"weights": "none", "width": config.lite_width} if config.backbone == "lite" else {}
        self.backbone = make_backbone(config.backbone, representation=config.representation,
                                      fusion=config.network_fusion, max_disparity=config.max_disparity,
                                      device=self.dist.device(config.device), seed=config.seed, **extra)
        self.device = self.backbone.device
        self.network = self.backbone.network
        self.train_module = self.network  # what the training forward runs: the network, or its DDP wrapper
        if config.init_checkpoint:
            self._load_initial_weights(config.init_checkpoint)
        groups = (self.backbone.parameter_groups(config.learning_rate) if hasattr(self.backbone, "parameter_groups")
                  else self.network.parameter_groups(config.learning_rate))
        self.pyramid_weights = getattr(self.backbone, "pyramid_weights", DEFAULT_PYRAMID_WEIGHTS)
        self.optimizer = torch.optim.Adam(groups,
                                          betas=(config.beta1, config.beta2), weight_decay=config.weight_decay)
        self.schedule = WarmupCosineSchedule(self.optimizer, warmup=config.warmup_epochs, cycle=config.cycle_epochs,
                                             min_ratio=config.min_lr_ratio, unit=config.schedule_unit)
        self.epochs_done = 0
        self.global_step = 0
        self.history: list[EpochRecord] = []
        self.best_1pe = math.inf
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True  # fixed crop size: let cuDNN pick the fastest kernels
        if self.dist.enabled:
            self._wrap_data_parallel()

    def _wrap_data_parallel(self) -> None:
        """DistributedDataParallel around the network (after any initial weights: DDP broadcasts rank 0's)."""
        if self.device.type == "cuda":
            self.network = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.network)
            self.backbone.network = self.network
        ids = [self.device.index] if self.device.type == "cuda" else None
        self.train_module = torch.nn.parallel.DistributedDataParallel(self.network, device_ids=ids)

    # ------------------------------------------------------------------------------------------- weights
    def _load_initial_weights(self, path) -> None:
        ckpt = load_checkpoint(path)
        self._check_network(ckpt)
        other = ckpt.representation is not None and ckpt.representation != self.config.representation
        if other and not self.config.init_other_representation:
            raise CheckpointError(f"{path} was trained on {ckpt.representation!r}, not "
                                  f"{self.config.representation!r} (--init-other-representation starts from it "
                                  "anyway when the channels match)")
        # A Concat run may start from a plain (baseline) checkpoint: its LiDAR branch then starts from the seeded init.
        ignore = (LIDAR_PREFIX,) if self.config.network_fusion in ("concat", "guided_concat") and not ckpt.lidar_input \
            else ()
        narrowed = self._fit_width(ckpt)
        load_into(self.network, narrowed if narrowed is not None else ckpt, ignore_missing_prefixes=ignore)
        self.log(f"initial weights from {path}" + (f" (trained on {ckpt.representation})" if other else "")
                 + (" (LiDAR branch freshly initialised)" if ignore else "")
                 + (f" (narrowed to width {self.config.lite_width!r})" if narrowed is not None else ""))

    def _fit_width(self, ckpt) -> dict | None:
        """lite: the checkpoint's weights narrowed to this run's width when it is wider (None: same width);
        a narrower checkpoint is refused."""
        if self.config.backbone != "lite":
            return None
        have = (ckpt.levstereo or {}).get("width", "full")
        want = self.config.lite_width
        if have == want:
            return None
        if have not in LITE_WIDTHS:
            raise CheckpointError(f"{ckpt.path} holds a lite network of unknown width {have!r}")
        if LITE_WIDTHS[have].refinement < LITE_WIDTHS[want].refinement:
            raise CheckpointError(f"{ckpt.path} holds a lite network of width {have!r}, narrower than this run's "
                                  f"{want!r}: it cannot be widened")
        return narrowed_state_dict(ckpt.state_dict, self.network)

    def _check_network(self, ckpt) -> None:
        network = (ckpt.levstereo or {}).get("network", "secff")
        if network != self.config.backbone:
            raise CheckpointError(f"{ckpt.path} holds {network!r} weights; this run trains {self.config.backbone!r}")

    # ------------------------------------------------------------------------------------------- loops
    def _loader(self, epoch: int) -> torch.utils.data.DataLoader:
        self.dataset.set_epoch(epoch)
        sampler = GlobalBatchSampler(len(self.dataset), self.config.batch_size,
                                     sample_seed(self.config.seed, epoch, 0, 2), self.dist.rank, self.dist.world_size)
        return torch.utils.data.DataLoader(
            self.dataset, batch_sampler=sampler, num_workers=self.config.num_workers, collate_fn=collate,
            pin_memory=self.device.type == "cuda",
        )

    def train_epoch(self, epoch: int, step_losses: list[float] | None = None) -> EpochRecord:
        """Run epoch ``epoch`` (0-based) and return its record (``record.epoch = epoch + 1``)."""
        cfg = self.config
        loader = self._loader(epoch)
        steps = len(loader) if not cfg.max_steps_per_epoch else min(len(loader), cfg.max_steps_per_epoch)
        record = EpochRecord(epoch=epoch + 1)
        self.network.train()
        losses = []
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=steps, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="step", file=sys.stderr)
        t_start = time.perf_counter()
        t_wait = time.perf_counter()
        for i, batch in enumerate(loader):
            if i >= steps:
                break
            record.data_seconds += time.perf_counter() - t_wait
            self.schedule.set_position(epoch, i / steps)
            if not self.dist.all_true(batch is not None, self.device):  # every rank steps, or none does
                record.empty_batches += 1
            else:
                loss = self.train_step(batch)
                if not math.isfinite(loss):
                    raise TrainingError(f"training diverged: loss {loss} at epoch {epoch + 1}, step {i + 1} "
                                        "(lower --lr)")
                losses.append(loss)
                record.lidar_fallbacks += int(batch["fallback"].sum())
                if step_losses is not None:
                    step_losses.append(loss)
                self.global_step += 1
                self._log_json({"kind": "step", "epoch": epoch + 1, "step": i + 1, "global_step": self.global_step,
                                "loss": loss, "lr": self.schedule.learning_rates[0]})
                if (i + 1) % cfg.log_every == 0 and bar is None:
                    self.log(f"epoch {epoch + 1} step {i + 1}/{steps} loss {np.mean(losses[-cfg.log_every:]):.4f} "
                             f"lr {self.schedule.learning_rates[0]:.3g}")
            if bar is not None:
                bar.update(1)
                if losses:
                    bar.set_postfix(loss=f"{losses[-1]:.3f}")
            t_wait = time.perf_counter()
        if bar is not None:
            bar.close()
        record.steps = len(losses)
        record.loss = float(np.mean(losses)) if losses else math.nan
        record.learning_rate = self.schedule.learning_rates[0]
        record.seconds = time.perf_counter() - t_start
        return record

    def train_step(self, batch: dict) -> float:
        """One gradient step on a batch from :func:`~levstereo_core.training.dataset.collate`; returns the loss."""
        hints = batch.get("hints")
        wrapper = {"module": self.train_module} if self.train_module is not self.network else {}
        pyramid = self.backbone.forward(batch["left"], batch["right"], hints, **wrapper)
        gt = batch["gt"].to(self.device, non_blocking=True)
        normalizer = None
        if self.dist.enabled:  # the global batch's mean, whatever each rank's share of valid pixels
            valid = (torch.isfinite(gt) & (gt > 0)).sum().to(torch.float64)
            normalizer = max(float(self.dist.sum(valid)), 1.0) / self.dist.world_size
        loss = multiscale_disparity_loss(pyramid, gt, kind=self.config.loss, weights=self.pyramid_weights,
                                         normalizer=normalizer)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.dist.enabled:
            return float(self.dist.sum(loss.detach().double())) / self.dist.world_size
        return float(loss.detach())

    def validate(self) -> dict | None:
        """1PE / 2PE / MAE (official protocol: full frames, padded as at test time) over the validation frames."""
        if self.val_dataset is None or not self.dist.is_main:  # rank 0 validates
            return None
        acc = MetricsAccumulator()
        rejected = 0
        was_training = self.network.training
        self.network.eval()
        try:
            for item in range(len(self.val_dataset)):
                try:
                    prepared, gt = self.val_dataset.prepare(item)
                except RequestRejected:
                    rejected += 1
                    continue
                disparity = self.backbone.predict(prepared.left_stack, prepared.right_stack, hints=prepared.hints)
                acc.add(disparity, gt)
        finally:
            self.network.train(was_training)
        means, count = acc.result()
        out = {name: float(means[name]) for name in VALIDATION_METRICS}
        out["frames"] = count
        out["rejected"] = rejected
        return out

    # ------------------------------------------------------------------------------------------- driver
    def fit(self) -> TrainResult:
        """Train from :attr:`epochs_done` to ``config.epochs``, validating and checkpointing as configured."""
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._write_config()
        result = TrainResult(epochs=list(self.history))
        if self.epochs_done >= cfg.epochs:
            self.log(f"nothing to do: {self.epochs_done} of {cfg.epochs} epochs are done")
            if not (self.out_dir / "final.pth").is_file():  # a run stopped at its last epoch: finish its outputs
                result.final_checkpoint = self._save_weights(self.out_dir / "final.pth")
                self._write_summary(result)
            return result
        if self.epochs_done == 0 and cfg.validate_untrained and self.val_dataset is not None:
            record = EpochRecord(epoch=0, validation=self.validate())
            self._finish_epoch(record, result)
        self.log(f"training {cfg.representation} / fusion {cfg.fusion} on {self.device}: {len(self.dataset)} frames, "
                 f"epochs {self.epochs_done + 1}..{cfg.epochs}, batch {cfg.batch_size}")
        for epoch in range(self.epochs_done, cfg.epochs):
            record = self.train_epoch(epoch, result.step_losses)
            self.epochs_done = epoch + 1
            last = self.epochs_done == cfg.epochs
            if cfg.validate_every and (self.epochs_done % cfg.validate_every == 0 or last):
                record.validation = self.validate()
            self._finish_epoch(record, result)
            if self.epochs_done % cfg.checkpoint_every == 0 or last:
                self.save_epoch_checkpoint()
        result.final_checkpoint = self._save_weights(self.out_dir / "final.pth")
        self._write_summary(result)
        self.dist.barrier()  # the other ranks return once rank 0 has written everything
        return result

    def _finish_epoch(self, record: EpochRecord, result: TrainResult) -> None:
        self.history.append(record)
        result.epochs.append(record)
        self._log_json({"kind": "epoch", **record.as_dict()})
        parts = [f"epoch {record.epoch}/{self.config.epochs}"]
        if record.steps:
            parts.append(f"loss {record.loss:.4f} ({record.steps} steps, {record.seconds:.1f} s, "
                         f"lr {record.learning_rate:.3g})")
        elif record.epoch == 0:
            parts.append("untrained")
        if record.validation:
            v = record.validation
            parts.append(f"val 1PE {v['1PE']:.2f} 2PE {v['2PE']:.2f} MAE {v['MAE']:.3f} ({v['frames']} frames)")
            if v["frames"] and v["1PE"] < self.best_1pe and record.epoch > 0:
                self.best_1pe = v["1PE"]
                self._save_weights(self.out_dir / "best.pth")
        self.log(" · ".join(parts))

    # ------------------------------------------------------------------------------------------- checkpoints
    def _training_state(self) -> dict:
        state = {
            "epochs_done": self.epochs_done,
            "global_step": self.global_step,
            "fusion": self.config.fusion,
            "best_1pe": self.best_1pe,
            "rng_torch": torch.get_rng_state(),
            "history": [r.as_dict() for r in self.history],
        }
        if torch.cuda.is_available():
            state["rng_cuda"] = torch.cuda.get_rng_state_all()
        return state

    def save_epoch_checkpoint(self) -> Path:
        """Write ``checkpoints/epoch_NNN.pth`` (resumable) and copy it to ``last.pth``."""
        folder = self.out_dir / "checkpoints"
        path = folder / f"epoch_{self.epochs_done:03d}.pth"
        if not self.dist.is_main:  # rank 0 writes; the weights are the same on every rank
            return path
        self.backbone.save(path, epoch=self.epochs_done, optimizer=self.optimizer, scheduler=self.schedule,
                           args=to_mapping(self.config), levstereo={"training": self._training_state()})
        partial = self.out_dir / "last.pth.partial"
        shutil.copyfile(path, partial)
        os.replace(partial, self.out_dir / "last.pth")
        if self.config.keep_checkpoints:
            old = sorted(folder.glob("epoch_*.pth"))[:-self.config.keep_checkpoints]
            for stale in old:
                stale.unlink()
        return path

    def _save_weights(self, path: Path) -> Path:
        if not self.dist.is_main:
            return path
        return self.backbone.save(path, epoch=self.epochs_done, args=to_mapping(self.config),
                                  levstereo={"training": {"epochs_done": self.epochs_done, "fusion": self.config.fusion}})

    def resume(self, path) -> None:
        """Continue from a checkpoint written by :meth:`save_epoch_checkpoint`: weights, optimizer, scheduler,
        epochs done, step count, RNG state and history. The run's representation and network must match."""
        path = Path(path)
        ckpt = load_checkpoint(path)
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - load_checkpoint already read it; this is the same file
            raise CheckpointError(f"{path}: cannot read the training state ({exc})") from None
        self._check_network(ckpt)
        training = (ckpt.levstereo or {}).get("training")
        if not isinstance(training, dict) or raw.get("optimizer") is None or raw.get("scheduler") is None:
            raise CheckpointError(f"{path} holds weights only, no training state (resume from "
                                  "OUT/last.pth or OUT/checkpoints/epoch_NNN.pth; to start from these weights use "
                                  "--init-checkpoint)")
        cfg = self.config
        checks = [("representation", ckpt.representation, cfg.representation),
                  ("network fusion", (ckpt.levstereo or {}).get("fusion"), cfg.network_fusion),
                  ("fusion strategy", training.get("fusion"), cfg.fusion),
                  ("max disparity", ckpt.max_disparity, cfg.max_disparity)]
        if cfg.backbone == "lite":
            checks.append(("lite width", (ckpt.levstereo or {}).get("width", "full"), cfg.lite_width))
        for what, have, want in checks:
            if have is not None and have != want:
                raise TrainingError(f"{path} was trained with {what} {have!r}, this run uses {want!r} (resume with "
                                    f"the same setting, or start a new run with --init-checkpoint {path})")
        load_into(self.network, ckpt)
        self.optimizer.load_state_dict(raw["optimizer"])
        self.schedule.load_state_dict(raw["scheduler"])
        self.epochs_done = int(training["epochs_done"])
        self.global_step = int(training.get("global_step", 0))
        self.best_1pe = float(training.get("best_1pe", math.inf))
        self.history = [EpochRecord(**r) for r in training.get("history", [])]
        if "rng_torch" in training:
            torch.set_rng_state(training["rng_torch"])
        if "rng_cuda" in training and torch.cuda.is_available() and len(training["rng_cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(training["rng_cuda"])
        self.log(f"resumed from {path}: {self.epochs_done} epochs done, step {self.global_step}")

    # ------------------------------------------------------------------------------------------- logs
    def _log_json(self, entry: dict) -> None:
        if not self.dist.is_main:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with open(self.out_dir / "train_log.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")

    def _write_config(self) -> None:
        if not self.dist.is_main:
            return
        data = {"config": to_mapping(self.config),
                "train_data": [str(p) for p in self.dataset._paths], "train_frames": len(self.dataset),
                "val_data": [str(p) for p in self.val_dataset._paths] if self.val_dataset else [],
                "val_frames": len(self.val_dataset) if self.val_dataset else 0,
                "device": str(self.device), "processes": self.dist.world_size, "torch": torch.__version__}
        (self.out_dir / "config.json").write_text(json.dumps(data, indent=2))

    def _write_summary(self, result: TrainResult) -> None:
        if not self.dist.is_main:
            return
        data = {"epochs": [r.as_dict() for r in self.history],
                "final_checkpoint": str(result.final_checkpoint) if result.final_checkpoint else None,
                "best_val_1PE": None if math.isinf(self.best_1pe) else self.best_1pe}
        (self.out_dir / "summary.json").write_text(json.dumps(data, indent=2))
