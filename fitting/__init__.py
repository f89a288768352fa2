"""fitting: recover materials and lights from images with optimistix (see `fit`)."""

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
from ._solvers import SOLVERS as SOLVERS
from ._uncertainty import NOISE_8BIT as NOISE_8BIT
