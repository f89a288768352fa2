"""fitting: recover materials and lights from images with optimistix.

    import difflight as dl, fitting
    result = fitting.fit(scene, target)            # k_a, k_d, k_s (RGB) and shininess
    result = fitting.fit(scene, [t1, t2], views=[scene1, scene2],
                         free=["lights[0].diffuse", "material.diffuse"])
    print(result.summary())                          # table, verdict, RMS, timings, warnings
    fitted_scene = result.scene

- `fit`: one fit (any number of targets/views sharing the free parameters); `fit_batch`: many
  independent fits of one structure, vmapped and spread over local devices.
- `FitResult`: fitted scene, `parameters` (rows: name, start, value, stderr, bound, flags),
  `result`/`message`/`success`, `rms`, `steps`, `compile_time`, `solve_time`, `history`.
- Paths and bounds: `fitting._free` (`valid_paths(scene)` lists them); solvers:
  `fitting._solvers`; standard errors and undetermined combinations: `fitting._uncertainty`.
"""

from ._batch import BatchFitResult as BatchFitResult
from ._batch import fit_batch as fit_batch
from ._fit import Backend as Backend
from ._fit import default_backend as default_backend
from ._fit import fit as fit
from ._free import DEFAULT_FREE as DEFAULT_FREE
from ._free import FreeParam as FreeParam
from ._free import parse_free as parse_free
from ._free import valid_paths as valid_paths
from ._result import FitResult as FitResult
from ._result import ParameterRow as ParameterRow
from ._solve import clear_cache as clear_cache
from ._solvers import SOLVERS as SOLVERS
from ._uncertainty import NOISE_8BIT as NOISE_8BIT
