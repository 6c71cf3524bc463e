"""Colour maps and labelled image grids without plotting libraries (private)."""

from __future__ import annotations

import numpy as np


def turbo(x: np.ndarray) -> np.ndarray:
    """Values in [0, 1] ``(H, W)`` -> RGB ``(H, W, 3)`` in a turbo-like map (blue low, red high)."""
    x = np.clip(x, 0.0, 1.0)
    r = np.clip(1.5 - np.abs(4 * x - 3), 0, 1)
    g = np.clip(1.5 - np.abs(4 * x - 2), 0, 1)
    b = np.clip(1.5 - np.abs(4 * x - 1), 0, 1)
    return np.stack([r, g, b], -1)


def depth_rgb(depth: np.ndarray, lo: float, hi: float, valid: np.ndarray | None = None) -> np.ndarray:
    rgb = turbo((depth - lo) / max(hi - lo, 1e-9))
    if valid is not None:
        rgb = rgb * valid[..., None]
    return rgb


def error_rgb(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, max_rel: float = 0.10) -> np.ndarray:
    """Relative error ``|pred - gt| / gt`` from 0 (black) to ``max_rel`` and above (white-hot)."""
    rel = np.where(valid, np.abs(pred - gt) / np.where(gt > 0, gt, 1.0), 0.0)
    x = np.clip(rel / max_rel, 0, 1)
    rgb = np.stack([np.clip(3 * x, 0, 1), np.clip(3 * x - 1, 0, 1), np.clip(3 * x - 2, 0, 1)], -1)
    return rgb * valid[..., None]


def labelled_grid(tiles: list[tuple[str, np.ndarray]], columns: int, scale: int = 2) -> np.ndarray:
    """Tiles ``(H, W, 3)`` in [0, 1] with a caption above each, as one uint8 image."""
    from PIL import Image, ImageDraw

    h, w = tiles[0][1].shape[:2]
    h, w = h * scale, w * scale
    cap = 16
    rows = (len(tiles) + columns - 1) // columns
    canvas = Image.new("RGB", (columns * (w + 4) + 4, rows * (h + cap + 4) + 4), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, (title, img) in enumerate(tiles):
        r, c = divmod(i, columns)
        x0, y0 = 4 + c * (w + 4), 4 + r * (h + cap + 4)
        tile = Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).resize((w, h), Image.NEAREST)
        canvas.paste(tile, (x0, y0 + cap))
        draw.text((x0, y0 + 2), title, fill=(0, 0, 0))
    return np.asarray(canvas)
