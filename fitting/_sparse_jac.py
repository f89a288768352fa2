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

__all__ = ["ChannelPattern", "channel_pattern", "sparse_normal_equations"]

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


def sparse_normal_equations(residual: Callable, pattern: ChannelPattern,
                            blocks: Sequence[tuple[int, tuple[int, ...]]]) -> Callable:
    """`(z, args) -> (r, J^T r, J^T J)` of `residual(z, args)`, whose rows are, per target,
    its channels x `P` pixels (channel-major), `blocks` = ((P, channels), ...) in order."""
    n = len(pattern.group)
    G = pattern.n_groups

    def normal(z, args):
        r, lin = jax.linearize(lambda y: residual(y, args), z)
        # (m, G + 1): the compressed columns and the residual, rows as the residual's
        X = jnp.concatenate([jax.vmap(lin, out_axes=1)(pattern.seeds(z.dtype)), r[:, None]],
                            axis=1)
        H = jnp.zeros((n, n), r.dtype)
        g = jnp.zeros((n,), r.dtype)
        off = 0
        for P, chans in blocks:
            size, nc = P * len(chans), len(chans)
            Xt = X[off:off + size].reshape(nc, P, G + 1)
            # per channel the sums over pixels of all products of two columns: one batched
            # dot (channel-major rows make each channel's block contiguous)
            gram = jnp.einsum("cpa,cpb->cab", Xt, Xt)
            for ci, ch in enumerate(chans):
                cols = np.asarray([j for j in range(n) if ch in pattern.channels[j]], int)
                if cols.size == 0:
                    continue
                grp = np.asarray([pattern.group[j] for j in cols], int)
                block = gram[ci]
                H = H.at[np.ix_(cols, cols)].add(block[np.ix_(grp, grp)])
                g = g.at[cols].add(block[grp, G])
            off += size
        if off != r.shape[0]:
            raise AssertionError(f"residual has {r.shape[0]} rows, blocks {off}")
        return r, g, H

    return normal
