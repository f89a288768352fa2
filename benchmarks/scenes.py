"""Reference scenes of the benchmarks (import with `benchmarks/` on sys.path: `from scenes import
torus_256`).

- `torus_256()`: "torus-256" of the README: torus R = 1, r = 0.4, 48 x 24 segments (2,304
  triangles), eye (0, -3, 2.5) looking at the origin, up +z, fovy 45, near 0.1, far 100, one
  point light at world (2, -2, 3), 256 x 256.
- `torus_faces(n_major, n_minor, size)`: the same view of the same torus tessellated more
  finely (faces vary at fixed pixels); `mesh_100k(size=512)` is its 320 x 160 (102,400
  triangles) version.
"""

from __future__ import annotations

import jax.numpy as jnp

import difflight as dl

__all__ = ["torus_256", "torus_faces", "mesh_100k", "MATERIAL", "LIGHT", "cast"]

MATERIAL = dl.Material(ambient=(0.2, 0.1, 0.1, 1.0), diffuse=(0.7, 0.3, 0.2, 1.0),
                       specular=(0.6, 0.6, 0.6, 1.0), shininess=32.0)
LIGHT = dl.Light.point((2.0, -2.0, 3.0), diffuse=(1.0, 1.0, 1.0, 1.0),
                       specular=(1.0, 1.0, 1.0, 1.0))


def cast(tree, dtype):
    """Every inexact array of `tree` as `dtype`."""
    import equinox as eqx
    import jax
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def torus_faces(n_major: int = 48, n_minor: int = 24, size: int = 256, *,
                shading: str = "phong", mode: str = "hard", sigma: float = 0.5,
                gamma: float = 1e-3, candidates: int = 8, tile: int = 8, samples: int = 1,
                dtype=jnp.float32) -> dl.Scene:
    """The torus-256 view of a torus with `n_major x n_minor` segments at `size x size`."""
    cam = dl.Camera.look_at((0.0, -3.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0,
                            aspect=1.0, near=0.1, far=100.0)
    mesh = dl.torus(1.0, 0.4, n_major, n_minor)
    scene = dl.Scene(objects=[dl.Object(mesh, material=MATERIAL, shading=shading)],
                     lights=[LIGHT], camera=cam, width=size, height=size,
                     raster=dl.RasterSettings(mode=mode, sigma=sigma, gamma=gamma,
                                              candidates=candidates, tile=tile,
                                              samples=samples))
    return cast(scene, dtype)


def torus_256(**kwargs) -> dl.Scene:
    """torus-256 (Phong, hard mode, float32 unless given); keywords as `torus_faces`."""
    return torus_faces(48, 24, 256, **kwargs)


def mesh_100k(size: int = 512, **kwargs) -> dl.Scene:
    """The torus-256 view of a 102,400-triangle torus (320 x 160 segments)."""
    return torus_faces(320, 160, size, **kwargs)
