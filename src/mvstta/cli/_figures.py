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


#: the background of a cloud coloured by error (whose largest errors are white)
ERROR_BACKGROUND = (0.72, 0.78, 0.86)


def cloud_rgb(points: np.ndarray, colors: np.ndarray, K: np.ndarray, E: np.ndarray, size: tuple[int, int],
              background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """Points ``(N, 3)`` with colours ``(N, 3)`` in [0, 1] seen by a camera (K at ``size = (h, w)``, E
    world-to-camera): each pixel shows its nearest point, ``background`` where none lands."""
    h, w = size
    cam = points @ E[:3, :3].T + E[:3, 3]
    front = cam[:, 2] > 0
    cam, colors = cam[front], colors[front]
    uv = cam @ K.T
    u = np.round(uv[:, 0] / uv[:, 2]).astype(np.int64)
    v = np.round(uv[:, 1] / uv[:, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z, colors = u[inside], v[inside], cam[inside, 2], colors[inside]
    order = np.argsort(-z)  # far first: the nearest point of a pixel is written last
    image = np.empty((h, w, 3))
    image[:] = background
    image[v[order], u[order]] = colors[order]
    return image


def error_colors(distance: np.ndarray, max_distance: float) -> np.ndarray:
    """Distances ``(N,)`` -> RGB ``(N, 3)``: 0 black, ``max_distance`` and above white-hot (as :func:`error_rgb`)."""
    x = np.clip(distance / max(max_distance, 1e-12), 0, 1)
    return np.stack([np.clip(3 * x, 0, 1), np.clip(3 * x - 1, 0, 1), np.clip(3 * x - 2, 0, 1)], -1)
