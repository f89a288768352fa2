"""difflight.quick_compile_flags(): XLA accepts them (it aborts on an unknown flag) and a
render under them equals the default build's."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import difflight as dl

SCRIPT = """
import sys
import numpy as np
import difflight as dl
scene = dl.Scene(objects=[dl.Object(dl.uv_sphere(1.0, 12, 6), shading="phong")],
                 lights=[dl.Light.light0()], camera=dl.Camera.look_at((0.0, -3.0, 2.0)),
                 width=16, height=16)
np.save(sys.argv[1], np.asarray(dl.render(scene)))
"""


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_flags_are_accepted_and_change_nothing_but_speed(tmp_path):
    flags = dl.quick_compile_flags()
    assert "--xla_backend_optimization_level=0" in flags
    images = []
    for i, env_flags in enumerate((flags, "")):
        env = dict(os.environ, XLA_FLAGS=env_flags, JAX_ENABLE_X64="0")
        out = tmp_path / f"img{i}.npy"
        proc = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        images.append(np.load(out))
    np.testing.assert_allclose(images[0], images[1], atol=1e-6)
    assert images[0][..., 3].max() == 1.0
