"""Small helpers shared by the notebooks: image grids and analytic test surfaces.

Not part of the library: the notebooks import it from their own folder (`import _nbutil`).
Everything here is plain numpy / matplotlib; the lighting itself is always `difflight`'s.
Importing this module does not start JAX's backend, so `quick_compile_flags()` can set
`XLA_FLAGS` before the first computation.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

__all__ = ["show", "sphere_grid", "plane_grid", "as_rgb", "signed_image", "quick_compile_flags",
           "merge_meshes"]


BACKGROUND = (0.18, 0.18, 0.2)


def as_rgb(img, background=BACKGROUND) -> np.ndarray:
    """An (H, W, 3) numpy image from RGB or RGBA; RGBA is composited over `background`
    (a dark grey, so that black lighting terms and empty pixels can be told apart)."""
    a = np.asarray(img, np.float64)
    if a.ndim == 2:
        return np.clip(a, 0, 1)
    if a.shape[-1] == 4:
        alpha = a[..., 3:4]
        a = a[..., :3] * alpha + np.asarray(background) * (1 - alpha)
    return np.clip(a[..., :3], 0, 1)


def show(images, titles=None, ncols=None, size=2.4, cmap=None, suptitle=None,
         colorbar=False, vmin=None, vmax=None):
    """Show images side by side (RGB/RGBA as colours, 2-D arrays with `cmap`)."""
    images = list(images)
    n = len(images)
    ncols = ncols or n
    nrows = (n + ncols - 1) // ncols
    h, w = np.shape(images[0])[:2]
    panel_h = size * h / w + 0.25 * (titles is not None)          # keep the images' aspect
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, panel_h * nrows
                                                    + 0.3 * bool(suptitle)), squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i >= n:
            continue
        a = np.asarray(images[i])
        if a.ndim == 2:
            im = ax.imshow(a, cmap=cmap or "gray", vmin=vmin, vmax=vmax, interpolation="nearest")
            if colorbar:
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        else:
            ax.imshow(as_rgb(a), interpolation="nearest")
        if titles is not None:
            ax.set_title(titles[i], fontsize=9)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    plt.show()


def signed_image(a, ax, title=None, scale=None):
    """Draw a signed 2-D array with a symmetric red-blue colour map on `ax`."""
    a = np.asarray(a)
    s = scale if scale is not None else float(np.max(np.abs(a))) or 1.0
    im = ax.imshow(a, cmap="RdBu_r", vmin=-s, vmax=s, interpolation="nearest")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)
    return im


def sphere_grid(n: int = 128, radius: float = 1.0, centre_z: float = -3.0, margin: float = 1.05):
    """Eye-space points and normals of a sphere seen along -z, one per pixel of an n x n grid.

    The sphere (centre `(0, 0, centre_z)`) is sampled where an orthographic ray through each
    pixel hits it; pixels that miss it get the normal (0, 0, 0) and `mask` False.
    Returns `(positions (n, n, 3), normals (n, n, 3), mask (n, n))`, row 0 at the top (+y).
    """
    t = np.linspace(-margin * radius, margin * radius, n)
    x, y = np.meshgrid(t, -t)                       # row 0 is the top of the image
    r2 = (x * x + y * y) / radius**2
    mask = r2 <= 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, None))
    normals = np.stack([x / radius, y / radius, z], -1) * mask[..., None]
    positions = np.stack([x, y, centre_z + radius * z], -1)
    return positions, normals, mask


def plane_grid(n: int = 128, half: float = 2.0, z: float = -3.0):
    """Eye-space points of a square `[-half, half]^2` at depth `z` facing the eye (normal +z).

    Returns `(positions (n, n, 3), normals (n, n, 3))`, row 0 at the top (+y).
    """
    t = np.linspace(-half, half, n)
    x, y = np.meshgrid(t, -t)
    positions = np.stack([x, y, np.full_like(x, z)], -1)
    normals = np.broadcast_to(np.array([0.0, 0.0, 1.0]), positions.shape).copy()
    return positions, normals


def quick_compile_flags() -> str:
    """`difflight.quick_compile_flags()`: `XLA_FLAGS` for fast compiles, set before JAX starts
    computing (importing difflight does not start it)."""
    from difflight._xla import quick_compile_flags as flags

    return flags()


def merge_meshes(parts):
    """One `difflight.Mesh` from `(mesh, model_matrix)` pairs, in world coordinates (NumPy).

    Vertices go through the 4x4 model matrix, normals through the inverse transpose of its
    upper 3x3 (renormalised, as GL_NORMALIZE does); faces are re-indexed and kept in order.
    Objects that share material and shading can be drawn as one object this way: each object
    is a separate piece of the compiled shading program, so fewer objects compile faster.
    """
    import difflight as dl

    verts, faces, normals, base = [], [], [], 0
    for mesh, matrix in parts:
        m = np.asarray(matrix, np.float64)
        v = np.asarray(mesh.vertices, np.float64)
        n = np.asarray(mesh.with_normals().normals if mesh.normals is None else mesh.normals,
                       np.float64)
        n = n @ np.linalg.inv(m[:3, :3])                  # (M^-T n) for every row n
        verts.append(v @ m[:3, :3].T + m[:3, 3])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        normals.append(n / np.maximum(length, np.finfo(np.float64).tiny))   # 0 stays 0
        faces.append(np.asarray(mesh.faces) + base)
        base += len(v)
    dtype = np.asarray(parts[0][0].vertices).dtype
    return dl.Mesh(np.concatenate(verts).astype(dtype), np.concatenate(faces).astype(np.int32),
                   np.concatenate(normals).astype(dtype))
