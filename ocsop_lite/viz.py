"""First pictures: voxels projected into the image, a BEV label map, a 3D voxel render.

    ax = image_with_voxels(img, uv, labels, depth=depth)        # matplotlib, the crop with voxel dots
    ax = bev_labels(volume, fov_mask=fov)                        # class colours, outside-FoV shaded, unknown grey
    render_voxels_3d(volume, "scene.png", voxel_size=0.8, fov_mask=fov, invalid=inv)   # pyvista, off-screen
    save_figure(ax.figure, "bev.png")                            # temp file + rename

Colours are the paper's legend (``classes.COLORS_RGB``); unknown / invalid (255) is grey.
The numpy parts (``overlay_voxels``, ``bev_rgb``) are what the pictures show and what the tests
check; matplotlib (Agg) and pyvista (imported lazily, ``pyvista.OFF_SCREEN = True``) only draw them.

We chose (the paper only shows figures): in the BEV, each (x, y) column shows its top-most
semantic voxel (as seen from above); a column with no semantic voxel is grey when it holds an
unknown voxel, white when all empty; cells outside the camera FoV get 30 % of a blue tint (a
plain darkening would turn empty cells into the unknown grey). In the 3D render, unknown voxels
are grey at 20 % opacity (the paper's Fig. 4), voxels outside the FoV get the same tint. Image overlays use a z-buffer: the nearest voxel wins a pixel.
"""
from __future__ import annotations

import io

import numpy as np

from . import classes
from .config import FULL_VOXEL_SIZE, VOXEL_ORIGIN
from .io_utils import atomic_write_bytes, atomic_write_png

UNKNOWN_RGB = (128, 128, 128)
EMPTY_RGB = (255, 255, 255)
OUTSIDE_FOV_TINT = np.array([80.0, 120.0, 200.0])   # blended into cells outside the camera FoV
OUTSIDE_FOV_WEIGHT = 0.3


def shade_outside_fov(rgb: np.ndarray, outside: np.ndarray) -> np.ndarray:
    """Blend 30 % of a blue tint into the float colours (..., 3) where ``outside`` is set (in place)."""
    rgb[outside] = (1 - OUTSIDE_FOV_WEIGHT) * rgb[outside] + OUTSIDE_FOV_WEIGHT * OUTSIDE_FOV_TINT
    return rgb


def _plt():
    import matplotlib

    # keep a notebook's inline backend: matplotlib >= 3.9 names it "inline", older ones by module path
    if matplotlib.get_backend().lower() not in ("agg", "inline", "module://matplotlib_inline.backend_inline"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int = 120) -> None:
    """A matplotlib figure -> PNG through a temporary file + rename."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- image + voxels
def overlay_voxels(img: np.ndarray, uv: np.ndarray, labels: np.ndarray, depth: np.ndarray | None = None,
                   radius: int = 1, alpha: float = 1.0) -> np.ndarray:
    """Paint voxels (learning ids 1..19) at their rounded pixels (N, 2) into a copy of img (H, W, 3).

    Nearest voxel wins (z-buffer on ``depth``; without depth, later voxels are not preferred:
    all share depth 0 and any of them may win). Each voxel covers a (2r+1)^2 square.
    """
    img = np.asarray(img)
    H, W = img.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    labels = np.asarray(labels).reshape(-1)
    if len(labels) != len(uv):
        raise ValueError(f"labels ({len(labels)}) and uv ({len(uv)}) must have one entry per voxel")
    d = np.zeros(len(uv)) if depth is None else np.asarray(depth, dtype=np.float64).reshape(-1)
    keep = (labels > 0) & (labels < classes.NUM_CLASSES) & (d >= 0) & np.isfinite(uv).all(axis=1)
    pix, lab, d = np.round(uv[keep]).astype(np.int64), labels[keep].astype(np.int64), d[keep]
    offs = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offs, offs, indexing="ij")
    pu = (pix[:, 0:1] + du.reshape(1, -1)).reshape(-1)                # (n * (2r+1)^2,)
    pv = (pix[:, 1:2] + dv.reshape(1, -1)).reshape(-1)
    lab = np.repeat(lab, du.size)
    d = np.repeat(d, du.size)
    ok = (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
    flat, lab, d = pv[ok] * W + pu[ok], lab[ok], d[ok]
    zbuf = np.full(H * W, np.inf)
    np.minimum.at(zbuf, flat, d)
    win = d == zbuf[flat]
    out = img.reshape(H * W, -1).astype(np.float64).copy()
    colour = classes.COLORS_RGB[lab[win]].astype(np.float64)
    out[flat[win]] = (1 - alpha) * out[flat[win]] + alpha * colour
    return np.clip(np.round(out), 0, 255).astype(np.uint8).reshape(img.shape)


def image_with_voxels(img, uv, labels, depth=None, ax=None, radius: int = 1, alpha: float = 0.8, title=None):
    """Show the image with the voxels' class colours at their projected pixels; returns the axes."""
    plt = _plt()
    if ax is None:
        h, w = np.asarray(img).shape[:2]
        _, ax = plt.subplots(figsize=(10, 10 * h / w + 0.4))
    ax.imshow(overlay_voxels(img, uv, labels, depth, radius=radius, alpha=alpha))
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    return ax


# --------------------------------------------------------------------------- BEV
def bev_rgb(volume: np.ndarray, fov_mask: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) learning ids -> (X, Y, 3) uint8 in grid index order: the top-most semantic voxel
    per column, grey if the column has only empty/unknown with some unknown, white if all empty;
    columns with no voxel in ``fov_mask`` (X, Y, Z) tinted (``shade_outside_fov``)."""
    vol = np.asarray(volume)
    if vol.ndim != 3:
        raise ValueError(f"volume: expected (X, Y, Z) learning ids, got shape {vol.shape}")
    X, Y, Z = vol.shape
    sem = (vol > 0) & (vol < classes.NUM_CLASSES)                       # (X, Y, Z)
    has_sem = sem.any(axis=2)
    top = Z - 1 - np.argmax(sem[:, :, ::-1], axis=2)                    # (X, Y) highest semantic z
    top_label = np.take_along_axis(vol, top[..., None], axis=2)[..., 0]
    out = np.empty((X, Y, 3), np.float64)
    out[:] = EMPTY_RGB
    out[(vol == classes.IGNORE).any(axis=2) & ~has_sem] = UNKNOWN_RGB
    out[has_sem] = classes.COLORS_RGB[top_label[has_sem].astype(np.int64)]
    if fov_mask is not None:
        fov = np.asarray(fov_mask, dtype=bool)
        if fov.shape != vol.shape:
            raise ValueError(f"fov_mask: shape {fov.shape}, expected the volume's {vol.shape}")
        shade_outside_fov(out, ~fov.any(axis=2))
    return np.round(out).astype(np.uint8)


def bev_labels(volume, fov_mask=None, ax=None, voxel_size: float | None = None, origin=VOXEL_ORIGIN, title=None):
    """Bird's-eye view of a label volume: x (forward) up, y (left) to the left, metres on the axes."""
    plt = _plt()
    vol = np.asarray(volume)
    vs = voxel_size if voxel_size is not None else FULL_VOXEL_SIZE * 256 / vol.shape[0]
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 6))
    rgb = bev_rgb(vol, fov_mask)[::-1, ::-1]                           # rows: x descending, cols: y descending
    x0, y0 = origin[0], origin[1]
    ax.imshow(rgb, extent=(y0 + vol.shape[1] * vs, y0, x0, x0 + vol.shape[0] * vs), interpolation="nearest")
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title)
    return ax


def class_legend(ax, ids, *, unknown: bool = False, outside_fov: bool = False, **legend_kw):
    """A legend of class colours for the learning ids in ``ids`` (any iterable or array, e.g.
    ``np.unique(volume)``; 0 and 255 are skipped, each class once, in id order), optionally
    with the unknown grey and the outside-FoV tint. Placed right of the axes unless
    ``legend_kw`` says otherwise; returns the legend."""
    from matplotlib.patches import Patch

    vals = np.unique(np.asarray(ids if hasattr(ids, "__array__") else list(ids)).astype(np.int64))
    present = [int(i) for i in vals if 0 < i < classes.NUM_CLASSES]
    handles = [Patch(facecolor=classes.COLORS_RGB[i] / 255.0, edgecolor="k", lw=0.3, label=classes.CLASS_NAMES[i])
               for i in present]
    if unknown:
        handles.append(Patch(facecolor=np.array(UNKNOWN_RGB) / 255.0, edgecolor="k", lw=0.3, label="unknown"))
    if outside_fov:
        tint = shade_outside_fov(np.array([EMPTY_RGB], np.float64), np.array([True]))[0]
        handles.append(Patch(facecolor=tint / 255.0, edgecolor="k", lw=0.3, label="outside FoV (tint)"))
    kw = dict(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False, handlelength=1.0,
              borderaxespad=0.0)
    kw.update(legend_kw)
    return ax.legend(handles=handles, **kw)


# --------------------------------------------------------------------------- 3D
def voxel_colours(volume: np.ndarray, fov_mask=None, invalid=None):
    """Per-voxel colours for the 3D render: (semantic mask, unknown mask, rgb (X, Y, Z, 3) uint8)."""
    vol = np.asarray(volume)
    sem = (vol > 0) & (vol < classes.NUM_CLASSES)
    unknown = vol == classes.IGNORE
    if invalid is not None:
        unknown = unknown | np.asarray(invalid, dtype=bool)
        sem = sem & ~unknown
    rgb = classes.COLORS_RGB[np.where(sem, vol, 0).astype(np.int64)].astype(np.float64)
    if fov_mask is not None:
        shade_outside_fov(rgb, ~np.asarray(fov_mask, dtype=bool))
    return sem, unknown, np.round(rgb).astype(np.uint8)


def render_voxels_3d(volume, path, voxel_size: float, fov_mask=None, invalid=None, origin=VOXEL_ORIGIN,
                     window_size=(1000, 700), camera_position=None) -> np.ndarray:
    """Render a label volume (X, Y, Z) with pyvista off-screen and save it as PNG; returns the image.

    Semantic voxels opaque in class colours (outside-FoV tinted), unknown/invalid grey at 20 %.
    """
    import pyvista as pv

    pv.OFF_SCREEN = True
    vol = np.asarray(volume)
    sem, unknown, rgb = voxel_colours(vol, fov_mask, invalid)
    grid = pv.ImageData(dimensions=np.array(vol.shape) + 1, spacing=(voxel_size,) * 3, origin=origin)
    # VTK cell order is x fastest: Fortran order of the (X, Y, Z) array
    ids_sem = np.flatnonzero(sem.reshape(-1, order="F"))
    ids_unk = np.flatnonzero(unknown.reshape(-1, order="F"))
    plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    try:
        plotter.set_background("white")
        if ids_sem.size:
            cells = grid.extract_cells(ids_sem)
            cells.cell_data["rgb"] = rgb.reshape(-1, 3, order="F")[ids_sem]
            plotter.add_mesh(cells, scalars="rgb", rgb=True, show_edges=False)
        if ids_unk.size:
            plotter.add_mesh(grid.extract_cells(ids_unk), color=UNKNOWN_RGB, opacity=0.2, show_edges=False)
        ext = np.array(vol.shape) * voxel_size
        centre = np.asarray(origin) + ext / 2
        plotter.camera_position = camera_position or [
            (origin[0] - 0.55 * ext[0], centre[1], origin[2] + 1.0 * ext[0]), tuple(centre), (1.0, 0.0, 0.6)]
        img = plotter.screenshot(return_img=True)                    # (H, W, 3) uint8
    finally:
        plotter.close()
    atomic_write_png(path, img)
    return img
