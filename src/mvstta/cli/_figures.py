"""The commands' pictures (private), drawn with matplotlib (imported here only, on the Agg canvas: no display).

Depth is drawn in ``turbo`` between the ground truth's range, errors in ``inferno`` from 0 (black); a pixel without
ground truth is grey in every panel, so it never reads as "no error".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: pixels without ground truth, and the background of rendered clouds
NO_DATA = "#b8b8b8"
DEPTH_MAP, ERROR_MAP, CONFIDENCE_MAP = "turbo", "inferno", "viridis"


def figure(rows: int, columns: int, panel: tuple[float, float]):
    """A figure of ``rows x columns`` panels of ``panel`` inches (width, height): ``(fig, axes[rows][columns])``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(columns * panel[0] + 1.2, rows * panel[1] + 0.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, columns, squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    return fig, axes


def save(fig, path: Path) -> Path:
    """``fig`` as a PNG at ``path`` (a temporary file, then renamed: never half a picture)."""
    import io

    from ..data.io import write_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, buf.getvalue())
    return path


def image_panel(ax, image: np.ndarray, title: str) -> None:
    """An RGB ``(H, W, 3)`` image in [0, 1]."""
    ax.imshow(np.clip(image, 0, 1), interpolation="nearest")
    ax.set_title(title, fontsize=10)


def depth_panel(ax, depth: np.ndarray, lo: float, hi: float, title: str, valid: np.ndarray | None = None):
    """Depth ``(H, W)`` between ``lo`` and ``hi``; ``valid`` False pixels grey. Returns the image (for a colour
    bar)."""
    shown = np.ma.masked_array(depth, mask=~np.isfinite(depth) if valid is None else ~valid)
    im = ax.imshow(shown, cmap=_cmap(DEPTH_MAP), vmin=lo, vmax=hi, interpolation="nearest")
    ax.set_title(title, fontsize=10)
    return im


def relative_error(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``|pred - gt| / gt`` in percent where ``valid``, NaN elsewhere."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(valid & (gt > 0), 100.0 * np.abs(pred - gt) / gt, np.nan)


def error_panel(ax, percent: np.ndarray, top: float, title: str, cmap: str = ERROR_MAP):
    """Errors in percent ``(H, W)`` (or any values from 0) from 0 to ``top`` (and above); NaN pixels grey. Returns
    the image."""
    im = ax.imshow(np.ma.masked_invalid(percent), cmap=_cmap(cmap), vmin=0.0, vmax=top,
                   interpolation="nearest")
    ax.set_title(title, fontsize=10)
    return im


def colour_bar(fig, im, axes, label: str) -> None:
    """A colour bar for ``im`` beside ``axes`` (a row or column of panels), with ``label`` (its units)."""
    bar = fig.colorbar(im, ax=list(np.ravel(axes)), shrink=0.9, pad=0.01)
    bar.set_label(label, fontsize=9)
    bar.ax.tick_params(labelsize=8)


def _cmap(name: str):
    from matplotlib import colormaps

    return colormaps[name].with_extremes(bad=NO_DATA)


def project(points: np.ndarray, K: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``(N, 3)`` in a camera (K, E world-to-camera): their nearest pixel columns and rows ``(N,)`` (int)
    and depths ``(N,)`` (points at depth <= 0 get meaningless pixels)."""
    cam = points @ E[:3, :3].T + E[:3, 3]
    uv = cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = np.round(uv[:, 0] / uv[:, 2]), np.round(uv[:, 1] / uv[:, 2])
    bad = ~(np.isfinite(u) & np.isfinite(v))
    u[bad], v[bad] = -1, -1
    return u.astype(np.int64), v.astype(np.int64), cam[:, 2]


def cloud_image(points: np.ndarray, values: np.ndarray, K: np.ndarray, E: np.ndarray,
                size: tuple[int, int]) -> np.ndarray:
    """Points ``(N, 3)`` seen by a camera (K at ``size = (h, w)``, E world-to-camera), each pixel holding the
    ``values`` ``(N, ...)`` of its nearest point: ``(h, w, ...)``, NaN where no point lands."""
    h, w = size
    u, v, z = project(points, K, E)
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z, values = u[inside], v[inside], z[inside], np.asarray(values, dtype=np.float64)[inside]
    order = np.argsort(-z)  # far first: the nearest point of a pixel is written last
    image = np.full((h, w, *values.shape[1:]), np.nan)
    image[v[order], u[order]] = values[order]
    return image


def cloud_rgb(points: np.ndarray, colors: np.ndarray, K: np.ndarray, E: np.ndarray,
              size: tuple[int, int]) -> np.ndarray:
    """`cloud_image` of colours ``(N, 3)`` in [0, 1]: an RGB image, `NO_DATA` grey where no point
    lands."""
    from matplotlib.colors import to_rgb

    image = cloud_image(points, colors, K, E, size)
    empty = np.isnan(image[..., 0])
    image[empty] = to_rgb(NO_DATA)
    return image
