"""Standard errors from the Jacobian at the solution, and the combinations targets don't determine.

With the residual Jacobian `J` (m x n) at the solution, in the local chart of `_free.py`
(scene units; two tangent angles per direction), the covariance of the least-squares estimate is

    cov = sigma^2 (J^T J)^-1,    sigma^2 = RSS / (m - n)

(m: residual entries with non-zero weight). It is computed from the SVD of `J S`, where `S`
holds a scale per coordinate (its own magnitude, floored: 1e-2 for colours and attenuation, 1
for shininess, exponent and cutoff, the vector's length for a position, 1 rad for a direction):
a singular vector `v` with singular value `s` is a combination whose change by one scale unit
changes the residual vector by `s` (2-norm). It is **undetermined** when that change is below
the noise, i.e. when its standard error would exceed its own scale:

    s < max(sigma, noise)      (noise: 1 / (255 sqrt 12), 8-bit quantisation, by default)

Each undetermined combination is reported by the fields with a large share in `v`
(|v_i| >= 0.3), e.g. "lights[0].diffuse x material.diffuse", and by those whose share alone
would give them a standard error above their scale (`|v_i| threshold / s >= 1`: in an exact
ambiguity such as `k_e + 0.2 k_a`, the emission's share can be 0.065); those fields get an
infinite standard error and the `undetermined` flag, as does a coordinate whose error over
all directions together exceeds its scale (`threshold^2 sum_k v_ki^2 / s_k^2 >= 1`). The
others' errors are the marginal ones over every direction, the undetermined included (a
pseudo-inverse on the determined subspace alone treated those as known exactly, and halved the
errors of parameters correlated with a flagged one: 0.0104 against a Monte Carlo spread of
0.0157), mapped to scene components with the chart's Jacobian `G` (`cov_x = G cov G^T`).
Directions with `s` below `1e-12 s_max` count as exact nulls (rounding).

A spot cutoff fitted with a soft cone edge also gets the interval of cutoffs that GL's hard
edge cannot tell apart (`fitting._cutoff`): where it is wider than the Jacobian says, its
spread is the standard error.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ._free import FreeParam

__all__ = ["Uncertainty", "analyse", "noise_threshold", "residual_sigma", "NOISE_8BIT"]

NOISE_8BIT = 1.0 / (255.0 * np.sqrt(12.0))
_SHARE = 0.3
_NULL_RTOL = 1e-12   # singular values below this times the largest are exact nulls (rounding)


@dataclasses.dataclass
class Uncertainty:
    """Standard errors per scene component and the undetermined combinations.

    - `stderr`: (n_comp,) standard errors in scene units (inf where undetermined).
    - `undetermined`: (n_comp,) bool.
    - `combinations`: one entry per undetermined combination: (field names, component names,
      the singular value `s`, the singular vector over local coordinates).
    - `sigma`: the residual standard deviation `sqrt(RSS / (m - n))`; `singular_values`: of `J S`.
    - `notes`: further warnings (a spot cutoff's interval, `fitting._cutoff`).
    """

    stderr: np.ndarray
    undetermined: np.ndarray
    combinations: list
    sigma: float
    singular_values: np.ndarray
    threshold: float
    notes: list = dataclasses.field(default_factory=list)

    def dead_field(self) -> bool:
        """Whether some field alone is an exact null direction: no change of it moves any
        compared residual (a light inside the object, every attenuation factor 0), as opposed
        to fields that only trade against each other (a light's colour and an albedo)."""
        null = _NULL_RTOL * float(np.max(self.singular_values, initial=0.0))
        return any(len(f) == 1 and s <= null for f, _, s, _ in self.combinations)

    def warnings(self) -> list[str]:
        out = list(self.notes)
        if self.singular_values.size and not np.any(self.singular_values):
            # no pixel moves at all: one cause, not one "add light setups" per field
            return out + ["no compared pixel depends on any free parameter (the Jacobian is "
                          "zero at the solution: the masks or weights may keep only pixels "
                          "no object covers, the object may be off-screen or hidden, or the "
                          "free lights light nothing the targets show), so nothing is "
                          "determined and every standard error is inf; compare pixels the "
                          "object covers, check the camera, or start the lights elsewhere"]
        for fields, comps, s, _ in self.combinations:
            what = " x ".join(fields)
            listed = ", ".join(comps[:_LISTED])
            if len(comps) > _LISTED:      # (a free mesh: hundreds of components)
                listed += f" and {len(comps) - _LISTED} more"
            out.append(f"the targets do not determine {what} (components "
                       f"{listed}; sensitivity {abs(s):.2g} < noise {self.threshold:.2g}); "
                       "their standard errors are reported as inf. Add targets that tell them "
                       "apart (another light setup: another camera does not separate a "
                       "light's colour from a material's), or hold some of them fixed")
        return out


_LISTED = 8   # components named in a warning (the parameter rows flag every undetermined one)


def _merge(combos):
    """Merge combinations that involve the same fields (e.g. the r, g, b of one ambiguity)."""
    out: dict[tuple, list] = {}
    for fields, comps, s, v in combos:
        e = out.setdefault(fields, [fields, [], s, v])
        e[1] += [c for c in comps if c not in e[1]]
        e[2] = max(e[2], s)
    return [tuple(e) for e in out.values()]


def residual_sigma(rss: float, m: int, n: int) -> float:
    """`sqrt(RSS / (m - n))`, inf without degrees of freedom."""
    dof = m - n
    return float(np.sqrt(rss / dof)) if dof > 0 else float("inf")


def noise_threshold(rss: float, m: int, n: int, noise: float | None = NOISE_8BIT) -> float:
    """The change of the residual vector (2-norm) below which the targets cannot tell two
    parameter values apart: `max(sigma, noise)` (0 when both are 0)."""
    sigma = residual_sigma(rss, m, n)
    return max(sigma if np.isfinite(sigma) else 0.0, noise or 0.0)


def analyse(R: np.ndarray, G: np.ndarray, scales: np.ndarray, rss: float, m: int,
            params: Sequence[FreeParam], noise: float | None = NOISE_8BIT,
            intervals: dict | None = None) -> Uncertainty:
    """Standard errors and undetermined combinations from `R` (J = QR) at the solution.

    `G` is the (n_comp, n_local) Jacobian of scene components w.r.t. local coordinates,
    `scales` the (n_local,) scale per local coordinate. `intervals`: per index into `params`
    of a one-component parameter, the `(lo, hi)` of values the targets cannot tell from the
    solution (`fitting._cutoff`); its standard error is at least the spread of a uniform
    distribution over it, `(hi - lo) / sqrt(12)`.
    """
    R = np.asarray(R, np.float64)
    G = np.asarray(G, np.float64)
    n = R.shape[1]
    local_names = [nm for p in params for nm in p.local_names]
    local_field = [p.path for p in params for _ in range(p.n_local)]
    comp_field = [p.path for p in params for _ in range(p.n_comp)]
    sigma = residual_sigma(rss, m, n)
    A = R * scales[None, :]
    if not np.all(np.isfinite(A)):
        A = np.where(np.isfinite(A), A, 0.0)
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    s = np.concatenate([s, np.zeros(n - s.size)])
    threshold = noise_threshold(rss, m, n, noise)
    if threshold == 0.0:
        threshold = 1e-12 * (s[0] if s.size else 1.0)
    null = _NULL_RTOL * (s[0] if s.size else 1.0)
    s_eff = np.maximum(s, null)
    s_eff = np.where(s_eff > 0, s_eff, 1.0)
    # (share * threshold / s)^2 per direction and coordinate: summed over the directions, the
    # coordinate's squared standard error in scale units at the threshold's noise
    reach = (Vt * (threshold / s_eff)[:, None]) ** 2 if n else np.zeros((0, 0))
    und_local = reach.sum(axis=0) >= 1.0 if n else np.zeros(0, bool)
    combos = []
    for i in range(n):
        if s[i] >= threshold:
            continue
        v = Vt[i]
        involved = (np.abs(v) >= _SHARE) | (reach[i] >= 1.0)
        if not involved.any():
            involved = np.abs(v) >= np.abs(v).max() * 0.5
        und_local |= involved
        fields = tuple(sorted({local_field[j] for j in np.flatnonzero(involved)}))
        comps = [local_names[j] for j in np.flatnonzero(involved)]
        combos.append((fields, comps, float(s[i]), v))
    # the marginal errors over every direction but the exact nulls, where only undetermined
    # coordinates (infinite anyway) have a share beyond rounding
    det = s > null
    Vd = Vt[det]
    if np.isfinite(sigma):
        # cov of the scaled coordinates u = delta / scales: sigma^2 V diag(1/s^2) V^T
        cov_u = (Vd.T / s[det] ** 2) @ Vd * sigma ** 2
        cov_local = cov_u * scales[:, None] * scales[None, :]
        cov_x = G @ cov_local @ G.T
        stderr = np.sqrt(np.maximum(np.diag(cov_x), 0.0)) if cov_x.size else np.zeros(0)
    else:
        # no degrees of freedom (no more live residuals than parameters): no error estimate
        # (inf times the covariance's zeros made NaNs and a RuntimeWarning)
        stderr = np.full(G.shape[0], np.inf)
    # A component is undetermined if any undetermined local coordinate moves it.
    und_comp = np.zeros(G.shape[0], bool)
    for j in np.flatnonzero(und_local):
        und_comp |= np.abs(G[:, j]) > 1e-12
        und_comp |= np.asarray([f == local_field[j] for f in comp_field]) & (
            np.asarray([p.kind == "direction" for p in params for _ in range(p.n_comp)]))
    stderr = np.where(und_comp, np.inf, stderr)
    notes = []
    offsets = np.concatenate([[0], np.cumsum([p.n_comp for p in params])])
    for i, (lo, hi) in (intervals or {}).items():
        k = int(offsets[i])
        spread = (hi - lo) / np.sqrt(12.0)
        if not und_comp[k] and spread > stderr[k]:
            notes.append(f"every {params[i].path} in [{lo:.4g}, {hi:.4g}] renders the "
                         f"targets alike with GL's hard cone edge; its standard error is that "
                         f"interval's spread, {spread:.2g} (the soft edge's Jacobian gave "
                         f"{stderr[k]:.2g})")
            stderr[k] = spread
    return Uncertainty(stderr=stderr, undetermined=und_comp, combinations=_merge(combos),
                       sigma=sigma, singular_values=s, threshold=float(threshold), notes=notes)
