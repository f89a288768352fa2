"""The static description of which lighting effects a set of parameters calls for.

The decision is taken *outside* any compiled function, from concrete values: a term that is
exactly zero (a black specular colour, attenuation (1, 0, 0), cutoff 180, w = 0 ...) is left out
of the program. Where a deciding value is traced (inside a user's `jit` or `grad`) or named as
free (being fitted), the general form is kept instead. The result is a frozen, hashable
dataclass, used as a static argument: equal structure shares one compiled program, a change of
numbers never recompiles and a change of structure does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Sequence
from typing import Literal

import numpy as np

from ._params import Light, LightModel, Material, concrete_value

__all__ = ["LightEffects", "ShadeEffects", "light_effects", "shade_effects", "GENERAL_LIGHT"]

LightKind = Literal["directional", "positional", "general"]


@dataclasses.dataclass(frozen=True)
class LightEffects:
    """What one light contributes and how it must be computed.

    - `kind`: "directional" (w = 0: one L for all points, no distance, no attenuation),
      "positional" (w != 0) or "general" (w traced: chosen per evaluation).
    - `spot`: the spot factor is computed (cutoff may differ from 180). Mesa applies the cone to
      directional lights too, with `cos_a = -L . D`, as the GL specification's equation reads.
    - `attenuation`: the `1 / (k_c + k_l d + k_q d^2)` factor is computed (positional only).
    - `ambient`, `diffuse`, `specular`: which of the three terms can be non-zero.
    """

    kind: LightKind = "general"
    spot: bool = True
    attenuation: bool = True
    ambient: bool = True
    diffuse: bool = True
    specular: bool = True

    @property
    def contributes(self) -> bool:
        return self.ambient or self.diffuse or self.specular

    @property
    def label(self) -> str:
        """One of: directional, point, spot, directional spot, general."""
        if self.kind == "general":
            return "general"
        if self.kind == "directional":
            return "directional spot" if self.spot else "directional"
        return "spot" if self.spot else "point"


GENERAL_LIGHT = LightEffects()


@dataclasses.dataclass(frozen=True)
class ShadeEffects:
    """Every structural choice of the lighting program (all static).

    - `lights`: one `LightEffects` per light, in order.
    - `emission`, `global_ambient`: the `e_m` and `a_m * a_global` terms.
    - `local_viewer`, `specular_model`, `two_side`: from the `LightModel`.
    - `spot_softness`: 0 is GL's hard cone edge; a positive value replaces the step at the cone
      by a logistic of width `spot_softness` (in cosine units) so the cutoff gets a gradient.
    """

    lights: tuple[LightEffects, ...]
    emission: bool = True
    global_ambient: bool = True
    local_viewer: bool = False
    specular_model: str = "blinn-phong"
    two_side: bool = False
    spot_softness: float = 0.0

    def light_groups(self) -> tuple[tuple[LightEffects, tuple[int, ...]], ...]:
        """Lights with equal effects, grouped so each group is one vectorised computation."""
        groups: dict[LightEffects, list[int]] = {}
        for i, le in enumerate(self.lights):
            if le.contributes:
                groups.setdefault(le, []).append(i)
        return tuple((le, tuple(ix)) for le, ix in groups.items())

    def general(self) -> ShadeEffects:
        """The same light count and light-model switches with every term on: the reference
        program (its `spot_softness` kept) that this one must equal."""
        return dataclasses.replace(self, lights=(GENERAL_LIGHT,) * len(self.lights),
                                   emission=True, global_ambient=True)

    def describe(self) -> str:
        """A one-line human summary, e.g. for reports and benchmark tables."""
        parts = []
        for le, ix in self.light_groups():
            terms = "+".join(t for t in ("ambient", "diffuse", "specular") if getattr(le, t))
            att = ", attenuated" if le.attenuation else ""
            parts.append(f"{len(ix)} x {le.label} ({terms}{att})")
        extra = [n for n in ("emission", "global_ambient", "local_viewer", "two_side")
                 if getattr(self, n)]
        return "; ".join(parts + extra) + f"; {self.specular_model}"


def _maybe_nonzero(x, free: bool, channels: slice | None = None) -> bool:
    """False only if `x` is concrete, not free, and exactly zero (on `channels`)."""
    if free:
        return True
    v = concrete_value(x)
    if v is None:
        return True
    if channels is not None:
        v = v[..., channels]
    return bool(np.any(v != 0))


_RGB = slice(0, 3)


def light_effects(light: Light, materials: Sequence[Material], *,
                  free: Collection[str] = (), material_free: Collection[str] = ()) -> LightEffects:
    """The effects of one light on surfaces of the given materials.

    `free` names the light's fields being fitted, `material_free` the materials' fields
    (a free field is treated as possibly non-zero, whatever its current value).
    """
    w = None if "position" in free else concrete_value(light.position)
    cut = None if "spot_cutoff" in free else concrete_value(light.spot_cutoff)
    if w is None:
        kind: LightKind = "general"
    elif np.all(w[..., 3] == 0):
        kind = "directional"
    elif np.all(w[..., 3] != 0):
        kind = "positional"
    else:  # a batch of lights mixing both kinds
        kind = "general"
    spot = cut is None or bool(np.any(cut != 180))

    if kind == "directional":
        attenuation = False
    else:
        ks = []
        for f in ("constant_attenuation", "linear_attenuation", "quadratic_attenuation"):
            ks.append(None if f in free else concrete_value(getattr(light, f)))
        attenuation = any(k is None for k in ks) or not (
            np.all(ks[0] == 1) and np.all(ks[1] == 0) and np.all(ks[2] == 0))

    def term(name: str) -> bool:
        lit = _maybe_nonzero(getattr(light, name), name in free, _RGB)
        mat = any(_maybe_nonzero(getattr(m, name), name in material_free, _RGB) for m in materials)
        return lit and mat

    return LightEffects(kind=kind, spot=spot, attenuation=attenuation, ambient=term("ambient"),
                        diffuse=term("diffuse"), specular=term("specular"))


def shade_effects(materials: Material | Sequence[Material], lights: Sequence[Light],
                  light_model: LightModel, *, free_lights: Sequence[Collection[str]] | None = None,
                  material_free: Collection[str] = (), light_model_free: Collection[str] = (),
                  spot_softness: float = 0.0) -> ShadeEffects:
    """Derive the `ShadeEffects` of a material (or front and back materials) under `lights`.

    Concrete zeros switch terms off; traced or free values keep them on.
    """
    if isinstance(materials, Material):
        materials = (materials,)
    materials = tuple(materials)
    lights = tuple(lights)
    if free_lights is None:
        free_lights = [()] * len(lights)
    les = tuple(light_effects(li, materials, free=fr, material_free=material_free)
                for li, fr in zip(lights, free_lights, strict=True))
    emission = any(_maybe_nonzero(m.emission, "emission" in material_free, _RGB)
                   for m in materials)
    global_ambient = _maybe_nonzero(light_model.ambient, "ambient" in light_model_free,
                                    _RGB) and any(
        _maybe_nonzero(m.ambient, "ambient" in material_free, _RGB) for m in materials)
    return ShadeEffects(lights=les, emission=emission, global_ambient=global_ambient,
                        local_viewer=light_model.local_viewer,
                        specular_model=light_model.specular, two_side=light_model.two_side,
                        spot_softness=float(spot_softness))


def general_effects(n_lights: int, light_model: LightModel) -> ShadeEffects:
    """Every effect on: the reference program that specialised ones must equal."""
    return ShadeEffects(lights=(GENERAL_LIGHT,) * n_lights, local_viewer=light_model.local_viewer,
                        specular_model=light_model.specular, two_side=light_model.two_side)
