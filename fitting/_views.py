"""The scene each target of a fit renders, for given values of the free parameters."""

from __future__ import annotations

from . import _free as F

__all__ = ["target_scenes"]


def target_scenes(st, data: dict, values: list) -> list:
    """Per target of the prepared structure `st` and its `data`: the scene with the free
    components set to `values` (scene units). A target without a view renders the main scene;
    a `views` function is applied to it (set once for all of them); a view scene gets the
    values itself."""
    main = None
    out = []
    for t, fn in enumerate(st.view_fns):
        if fn is not None:
            if main is None:
                main = F.set_values(data["scene"], st.params, values)
            out.append(fn(main))
        else:
            base = data["views"][t] if data["views"][t] is not None else data["scene"]
            out.append(F.set_values(base, st.params, values))
    return out
