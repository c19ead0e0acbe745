"""Pictures of events, hints and disparities: one colour map for the node's /disparity/image_color, the demo
and the evaluation panels."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from levstereo_core.events import Events


def colorize_disparity(disparity: np.ndarray, max_disparity: float | None = None) -> np.ndarray:
    """(H, W) disparity → (H, W, 3) uint8 RGB with the turbo colour map from 0 to ``max_disparity``
    (the map's maximum if None); invalid (0, negative, non-finite) pixels are black."""
    import cv2

    d = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    top = float(max_disparity) if max_disparity else (float(d[valid].max()) if valid.any() else 1.0)
    scaled = np.zeros(d.shape, dtype=np.uint8)
    if top > 0:
        scaled[valid] = np.clip(d[valid] * (255.0 / top), 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return np.ascontiguousarray(bgr[:, :, ::-1])


def event_image(events: Events, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8: white background, ON events blue, OFF events red (last event per pixel wins)."""
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    if len(events) == 0:
        return img
    inside = (events.x < width) & (events.y < height)
    x = events.x[inside].astype(np.intp)
    y = events.y[inside].astype(np.intp)
    on = events.p[inside] == 1
    img[y[on], x[on]] = (40, 80, 220)
    img[y[~on], x[~on]] = (220, 50, 40)
    return img


def save_panel(path: str | Path, tiles: Sequence[tuple[str, np.ndarray]], *, columns: int = 3) -> Path:
    """Save titled tiles in a grid as PNG. A tile is an (H, W, 3) uint8 image or an (H, W) disparity map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = (len(tiles) + columns - 1) // columns
    height, width = np.asarray(tiles[0][1]).shape[:2]
    scale = 4.0 / width
    fig, axes = plt.subplots(rows, columns, figsize=(columns * width * scale, rows * (height * scale + 0.4)),
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (title, tile) in zip(axes.ravel(), tiles):
        tile = np.asarray(tile)
        ax.imshow(tile if tile.ndim == 3 else colorize_disparity(tile))
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def disparity_tiles_shared_scale(maps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Colourise several disparity maps with one common maximum so that colours compare across tiles."""
    finite = [m[np.isfinite(m) & (m > 0)] for m in maps.values()]
    top = max((float(v.max()) for v in finite if v.size), default=1.0)
    return {name: colorize_disparity(m, top) for name, m in maps.items()}
