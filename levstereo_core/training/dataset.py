"""Training samples: for each ground-truth frame, the fused network inputs exactly as the online node builds them.

Per frame (a GT disparity map at ``t_d`` of a bag, DSEC or M3ED sequence, see
``levstereo_core.evaluation.sources``):

1. the two SBN event windows before ``t_d`` and the frame's LiDAR hint map;
2. ``FusionPipeline.prepare`` — crop to the common time range → BTH (bth / bth_single: fictitious events merged
   into both streams) → stacks → VSH (random patterns in both stacks) — the one implementation shared with the
   fusion node and ``levstereo eval``. For ``concentration`` the 12-channel MDES stacks are kept: the trainable
   ConcentrationNet inside the network reduces them;
3. augmentation (training only): one random crop window for both stacks, the GT and the hints (zero-padded on
   the top / right first when the frame is smaller than the crop, as the official test-time padding), then a
   vertical flip of all of them with probability ``vertical_flip``.

Randomness: each sample draws from generators seeded with ``(seed, epoch, index)`` — the crop, the flip and the
hallucination patterns — so a sample is the same whichever worker process builds it, and a resumed run sees
exactly the data an uninterrupted run would have seen.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch

from levstereo_core.pipeline import BACKBONE_METHODS, FusionConfig, FusionPipeline, PreparedInputs, RequestRejected
from levstereo_core.training.config import TrainConfig


class TrainingDataError(ValueError):
    """The training or validation data cannot be used (no frame with GT, a frame too small …)."""


@dataclass(frozen=True)
class NetworkInputsSpec:
    """What ``FusionPipeline.prepare`` needs to know about the network being trained: whether it carries its own
    (trainable) ConcentrationNet, in which case the 12-channel MDES stacks are handed over unreduced."""

    has_concentration_net: bool


@dataclass(frozen=True)
class FrameRef:
    """One GT frame of one source: ``source`` indexes the dataset's source list, ``index`` the frame in it."""

    source: int
    index: int
    t_d: int


# ------------------------------------------------------------------------------------------------ sources
def _is_sequence(source) -> bool:
    return hasattr(source, "sequence")  # evaluation.sources.SequenceSource (DSEC / M3ED, read lazily)


def frame_refs(source, source_id: int, num_events: int, frame_range: tuple[int, int] | None = None) -> list[FrameRef]:
    """The GT frames of a source (indices in ``[start, stop)`` if given), without loading their maps for
    dataset folders (DSEC / M3ED frames are read when a sample is built)."""
    if _is_sequence(source):
        seq = source.sequence
        times = np.asarray(seq.timestamps_ns, dtype=np.int64)
        refs = [FrameRef(source_id, int(i), int(times[i])) for i in seq.frame_indices(num_events=num_events)]
    else:
        refs = [FrameRef(source_id, f.index, f.t_d) for f in source.frames(0)]
    if frame_range is not None:
        start, stop = frame_range
        refs = [r for r in refs if start <= r.index < stop]
    return refs


def load_frame(source, ref: FrameRef) -> tuple[np.ndarray, object | None]:
    """``(gt (H, W) float32, hint map or None)`` of one frame."""
    if _is_sequence(source):
        seq = source.sequence
        gt = seq.disparity(ref.index).disparity
        hints = seq.hints(ref.index, 0) if getattr(source, "offset_hints", False) else seq.hints(ref.index)
        return np.asarray(gt, dtype=np.float32), hints
    if hasattr(source, "gt_maps") and hasattr(source, "scan_near"):  # evaluation.sources.ArraySource (bags)
        return np.asarray(source.gt_maps[ref.index], dtype=np.float32), source.scan_near(ref.t_d)
    for frame in source.frames(0):  # any other FrameSource: look the frame up
        if frame.index == ref.index:
            return np.asarray(frame.gt, dtype=np.float32), frame.hints
    raise TrainingDataError(f"{getattr(source, 'name', source)}: no frame {ref.index}")


# ------------------------------------------------------------------------------------------------ augmentation
def round_up(value: int, multiple: int) -> int:
    return -(-int(value) // int(multiple)) * int(multiple)


def effective_crop(height: int, width: int, crop_height: int, crop_width: int, multiple: int) -> tuple[int, int]:
    """The crop used for an ``height × width`` frame: the configured crop, shrunk to the frame padded up to the
    network's size multiple when the frame is smaller (a 72×96 frame with a 432×576 crop trains on 72×96)."""
    return min(crop_height, round_up(height, multiple)), min(crop_width, round_up(width, multiple))


def pad_top_right(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """Zero-pad the last two axes of ``array`` on the top and the right to at least ``height × width``."""
    top = max(0, height - array.shape[-2])
    right = max(0, width - array.shape[-1])
    if top == 0 and right == 0:
        return array
    pad = [(0, 0)] * (array.ndim - 2) + [(top, 0), (0, right)]
    return np.pad(array, pad)


def crop_and_flip(arrays: Sequence[np.ndarray], crop: tuple[int, int], rng: np.random.Generator,
                  flip_probability: float) -> list[np.ndarray]:
    """One random crop window (uniform offsets) and one optional vertical flip, applied to every array.

    ``arrays`` share their last two axes (H, W); each is zero-padded on the top / right to the crop first.
    Offsets, then the flip decision, are drawn from ``rng`` (in that order).
    """
    ch, cw = crop
    padded = [pad_top_right(a, ch, cw) for a in arrays]
    h, w = padded[0].shape[-2:]
    if any(a.shape[-2:] != (h, w) for a in padded):
        raise ValueError(f"arrays differ in size: {[a.shape for a in arrays]}")
    y0 = int(rng.integers(0, h - ch + 1))
    x0 = int(rng.integers(0, w - cw + 1))
    flip = bool(rng.random() < flip_probability)
    out = []
    for a in padded:
        c = a[..., y0:y0 + ch, x0:x0 + cw]
        if flip:
            c = c[..., ::-1, :]
        out.append(np.ascontiguousarray(c))
    return out


def sample_seed(seed: int, epoch: int, index: int, stream: int) -> int:
    """A 32-bit seed for one random stream (0 = augmentation, 1 = hallucination) of one sample in one epoch."""
    return int(np.random.SeedSequence([int(seed), int(epoch), int(index), int(stream)]).generate_state(1)[0])


# ------------------------------------------------------------------------------------------------ dataset
class TrainingFrames(torch.utils.data.Dataset):
    """GT frames of one or more sources as training (or validation) samples.

    Args:
        sources: frame sources (``levstereo_core.evaluation.sources.open_source(path)``).
        config: the training settings (representation, fusion, crop, flip, SBN size, seed).
        augment: random crop + flip (training); False gives the full frame (validation).
        frame_range: keep frames with index in ``[start, stop)`` of every source.
        fusion_config: base pipeline settings (None: ``FusionConfig`` defaults with the config's method,
            representation and ``num_events``).

    Items are dicts (or ``None`` for a frame without events, dropped by :func:`collate`):
    ``left``, ``right``: ``(C, h, w)`` float32 tensors (12-channel MDES for concentration); ``gt``: ``(h, w)``;
    ``hints``: ``(1, h, w)`` — only for the fusions that feed hints to the network (zeros when the scan was not
    usable); ``fallback``: 1 when the LiDAR part was skipped for this frame; ``hallucinated``: fictitious events
    added (BTH); ``index``: position in the dataset.
    """

    def __init__(self, sources: Sequence, config: TrainConfig, *, augment: bool = True,
                 frame_range: tuple[int, int] | None = None, fusion_config: FusionConfig | None = None):
        if not sources:
            raise TrainingDataError("no training data given")
        self.config = config
        self.augment = augment
        self.fusion_config = replace(fusion_config or FusionConfig(), method=config.fusion,
                                     representation=config.representation, num_events=config.num_events)
        self.network = NetworkInputsSpec(has_concentration_net=config.representation == "concentration")
        self.feeds_hints = config.fusion in BACKBONE_METHODS
        self._sources = list(sources)
        self._paths = [getattr(s, "name", None) for s in self._sources]
        self._pid = os.getpid()
        self.refs: list[FrameRef] = []
        for i, source in enumerate(self._sources):
            self.refs.extend(frame_refs(source, i, config.num_events, frame_range))
        if not self.refs:
            names = ", ".join(str(p) for p in self._paths)
            raise TrainingDataError(f"{names}: no frame with ground truth" +
                                    (f" in frames {frame_range[0]}:{frame_range[1]}" if frame_range else ""))
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the random draws of ``epoch`` (call before iterating a loader over this dataset)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.refs)

    def source(self, i: int):
        """Source ``i``; dataset folders are reopened in a new worker process (their HDF5 handles are not
        fork-safe), in-memory bags are shared."""
        if os.getpid() != self._pid:
            from levstereo_core.evaluation.sources import open_source

            self._sources = [open_source(p) if _is_sequence(s) else s for s, p in zip(self._sources, self._paths)]
            self._pid = os.getpid()
        return self._sources[i]

    def prepare(self, item: int) -> tuple[PreparedInputs, np.ndarray]:
        """The un-augmented network inputs of item ``item`` and its GT; raises ``RequestRejected`` without events."""
        ref = self.refs[item]
        source = self.source(ref.source)
        gt, hints = load_frame(source, ref)
        epoch = self.epoch if self.augment else 0  # validation draws the same patterns every epoch
        config = replace(self.fusion_config, seed=sample_seed(self.config.seed, epoch, item, 1))
        pipeline = FusionPipeline(config, source.height, source.width, self.network)
        left = source.window("left", ref.t_d, config)
        right = source.window("right", ref.t_d, config)
        prepared = pipeline.prepare(left, right, hints, ref.t_d)
        if gt.shape != prepared.left_stack.shape[-2:]:
            raise TrainingDataError(f"{self._paths[ref.source]} frame {ref.index}: GT {gt.shape} does not match "
                                    f"the stacks {prepared.left_stack.shape[-2:]}")
        return prepared, gt

    def __getitem__(self, item: int) -> dict | None:
        try:
            prepared, gt = self.prepare(item)
        except RequestRejected:
            return None
        arrays = [prepared.left_stack, prepared.right_stack, gt]
        if self.feeds_hints:
            hints = prepared.hints if prepared.hints is not None else np.zeros_like(gt)
            arrays.append(np.asarray(hints, dtype=np.float32)[None])
        if self.augment:
            h, w = gt.shape
            crop = effective_crop(h, w, self.config.crop_height, self.config.crop_width, self.config.size_multiple)
            rng = np.random.default_rng(sample_seed(self.config.seed, self.epoch, item, 0))
            arrays = crop_and_flip(arrays, crop, rng, self.config.vertical_flip)
        sample = {
            "left": torch.from_numpy(np.ascontiguousarray(arrays[0], dtype=np.float32)),
            "right": torch.from_numpy(np.ascontiguousarray(arrays[1], dtype=np.float32)),
            "gt": torch.from_numpy(np.ascontiguousarray(arrays[2], dtype=np.float32)),
            "fallback": int(prepared.result.method_applied != self.config.fusion),
            "hallucinated": prepared.result.hallucinated_left + prepared.result.hallucinated_right,
            "index": item,
        }
        if self.feeds_hints:
            sample["hints"] = torch.from_numpy(np.ascontiguousarray(arrays[3], dtype=np.float32))
        return sample


def collate(items: list[dict | None]) -> dict | None:
    """Stack samples into a batch, dropping frames without events; ``None`` when nothing is left.

    Frames of different sizes (several sources) cannot share a batch: that is an error naming the sizes.
    """
    items = [it for it in items if it is not None]
    if not items:
        return None
    sizes = {tuple(it["left"].shape) for it in items}
    if len(sizes) > 1:
        raise TrainingDataError(f"samples of different sizes in one batch: {sorted(sizes)} (use a crop that fits "
                                "every source)")
    batch = {key: torch.stack([it[key] for it in items]) for key in ("left", "right", "gt")}
    if "hints" in items[0]:
        batch["hints"] = torch.stack([it["hints"] for it in items])
    batch["fallback"] = torch.tensor([it["fallback"] for it in items])
    batch["hallucinated"] = torch.tensor([it["hallucinated"] for it in items])
    batch["index"] = torch.tensor([it["index"] for it in items])
    return batch
