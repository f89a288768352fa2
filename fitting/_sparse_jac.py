"""The normal equations of a material fit from a compressed Jacobian: colour channels do not mix.

On the terms path (only materials free, `fitting._fit`), residual row (pixel, channel c)
depends on a colour component (ambient, diffuse, specular, emission; front or back material)
only when the component is channel c: GL lights each channel on its own, and interpolation,
clamping, the soft blend, the background and supersampling are all per channel. The
shininess moves every channel. Columns whose channel sets are disjoint are structurally
orthogonal, so one forward-mode product gives all of them at once (the column compression of
Curtis, Powell and Reid, 1974): for the default free set, ambient / diffuse / specular /
shininess, 4 products instead of 10. `J^T J` and `J^T r` are then assembled channel by
channel from G x G Gram matrices of the compressed columns; the m x n Jacobian is never
formed.

A declared channel set may be larger than the true one (the alpha component of a colour is
declared to move the alpha channel, which on the terms path is the coverage and moves with
nothing): a superset keeps the compression exact, a missing channel would not, which is why
any other kind of parameter makes `channel_pattern` return None.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._free import FreeParam

__all__ = ["ChannelPattern", "channel_pattern", "normal_from_columns", "sparse_normal_equations"]

_ALL = frozenset(range(4))


@dataclasses.dataclass(frozen=True)
class ChannelPattern:
    """Per internal coordinate: the output channels (0-3, RGBA) it can move and its seed
    group (coordinates of one group move disjoint channels)."""

    channels: tuple[frozenset, ...]
    group: tuple[int, ...]

    @property
    def n_groups(self) -> int:
        return max(self.group) + 1 if self.group else 0

    def seeds(self, dtype) -> jax.Array:
        """(G, n): seed j of the forward-mode products (1 at the coordinates of group j)."""
        s = np.zeros((self.n_groups, len(self.group)))
        s[list(self.group), np.arange(len(self.group))] = 1.0
        return jnp.asarray(s, dtype)


def channel_pattern(params: Sequence[FreeParam]) -> ChannelPattern | None:
    """The `ChannelPattern` of material parameters (colours and shininess), None otherwise."""
    chans: list[frozenset] = []
    for p in params:
        if not p.in_material:
            return None
        field = p.keys[-1]
        if p.material_colour and p.kind == "interval" and p.n_local == p.n_comp:
            chans += [frozenset({"rgba".index(lab)}) for lab in p.labels]
        elif field == "shininess" and p.n_local == 1:
            chans.append(_ALL)
        else:
            return None
    group: list[int] = []
    used: list[set] = []              # per group: the channels its members move
    for c in chans:                   # greedy colouring in the order of the coordinates
        for g, u in enumerate(used):
            if not (u & c):
                u |= c
                group.append(g)
                break
        else:
            used.append(set(c))
            group.append(len(used) - 1)
    return ChannelPattern(channels=tuple(chans), group=tuple(group))


def sparse_normal_equations(residual_blocks: Callable, pattern: ChannelPattern,
                            block_channels: Sequence[int]) -> Callable:
    """`(z, args) -> (r, J^T r, J^T J, r^T r)` of the residual whose rows are the blocks
    `residual_blocks(z, args)` (a sequence of 1-D arrays, block b's rows all of channel
    `block_channels[b]`), `r` their concatenation.

    The compressed columns and the residual of all blocks of one size go into one (B, P,
    G + 1) array and one batched dot gives every block's Gram matrix (on XLA:CPU faster than
    a dot per block, or pixels minor: measured)."""
    def normal(z, args):
        rs, lin = jax.linearize(lambda y: tuple(residual_blocks(y, args)), z)
        if len(rs) != len(block_channels):
            raise AssertionError(f"{len(rs)} residual blocks, {len(block_channels)} channels")
        Ts = jax.vmap(lin, out_axes=1)(pattern.seeds(z.dtype))   # per block (P, G)
        g, H, rr = normal_from_columns(rs, Ts, pattern, block_channels)
        return jnp.concatenate(rs), g, H, rr

    return normal


def normal_from_columns(rs: Sequence, Ts: Sequence, pattern: ChannelPattern,
                        block_channels: Sequence[int]):
    """`(J^T r, J^T J, r^T r)` from each block's residual `rs[b]` (P,) and compressed columns
    `Ts[b]` (P, G): one (B, P, G + 1) batched dot per block size for the Gram matrices, then
    J^T J and J^T r by one gather and contraction each (static index maps, no scatters)."""
    n = len(pattern.group)
    G = pattern.n_groups
    group = np.asarray(pattern.group, int)
    dtype = rs[0].dtype
    grams, chans = [], []
    for P in sorted({r_b.shape[0] for r_b in rs}):    # blocks of one size: one dot
        ids = [b for b, r_b in enumerate(rs) if r_b.shape[0] == P]
        X = jnp.stack([jnp.concatenate([Ts[b], rs[b][:, None]], axis=1) for b in ids])
        grams.append(jnp.einsum("bpi,bpj->bij", X, X))   # (B, G + 1, G + 1)
        chans += [block_channels[b] for b in ids]
    gram = jnp.concatenate(grams)
    # M[b, j]: block b's rows move with coordinate j
    M = jnp.asarray([[float(ch in pattern.channels[j]) for j in range(n)] for ch in chans],
                    dtype)
    sub = gram[:, group[:, None], group[None, :]]      # (B, n, n)
    H = jnp.einsum("bij,bi,bj->ij", sub, M, M)
    g = jnp.einsum("bi,bi->i", gram[:, group, G], M)
    return g, H, jnp.sum(gram[:, G, G])   # r^T r from the Grams
