"""difflight: OpenGL's fixed-function lighting, differentiable, in JAX."""

from ._effects import LightEffects as LightEffects
from ._effects import ShadeEffects as ShadeEffects
from ._effects import general_effects as general_effects
from ._effects import shade_effects as shade_effects
from ._lighting import shade as shade
from ._lighting import shade_points as shade_points
from ._params import Light as Light
from ._params import LightModel as LightModel
from ._params import Material as Material
from ._tracing import reset_trace_counts as reset_trace_counts
from ._tracing import trace_count as trace_count

__version__ = "0.1.0"
from ._camera import Camera as Camera
from ._camera import look_at as look_at
from ._camera import normal_matrix as normal_matrix
from ._camera import ortho as ortho
from ._camera import perspective as perspective
from ._camera import rotate as rotate
from ._camera import scale as scale
from ._camera import transform_lights as transform_lights
from ._camera import transform_points as transform_points
from ._camera import translate as translate
from ._mesh import Mesh as Mesh
from ._scene import Object as Object
from ._scene import RasterSettings as RasterSettings
from ._scene import Scene as Scene
