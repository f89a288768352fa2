"""Reference harness: real OpenGL 1.x fixed-function lighting from Mesa, through OSMesa.

Pure NumPy + PyOpenGL (no dependency on difflight), so the tests can compare
difflight against an independent implementation of
/work/shared/reference/gl-lighting-equation.md.

Setup: Debian/Ubuntu package ``libosmesa6`` (pulls in libglapi-mesa and libllvm15) plus
``pip install PyOpenGL numpy``. Debian ships only ``libOSMesa.so.8`` (and a
``libOSMesa.so.6`` link); PyOpenGL >= 3.1.7 also tries versioned names ``libOSMesa.so.9..0``
and finds it, so ``libosmesa6-dev`` (the unversioned ``libOSMesa.so``) is not needed.
``PYOPENGL_PLATFORM=osmesa`` is set below before OpenGL is imported, so import this module
before anything else imports OpenGL (PyOpenGL picks its platform once per process).
Numbers below are llvmpipe's; GALLIUM_DRIVER=softpipe would give a different rasteriser.

API
    available() -> bool, unavailable_reason() -> str, gl_info() -> dict
    mesa_vertex_colors(positions, normals, material, lights, light_model) -> (N, 4)
    mesa_render_frame(vertices, faces, vertex_normals, model_view, projection, width,
                      height, material, lights, light_model, ...) -> (H, W, 4)
Dicts must be complete (see DEFAULT_MATERIAL / DEFAULT_LIGHT / DEFAULT_LIGHT_MODEL, which
hold the GL_LIGHT0 / fresh-context values) so nothing falls back silently on GL's defaults.

Findings (Mesa 22.3.6, "4.5 (Compatibility Profile) Mesa 22.3.6",
renderer "llvmpipe (LLVM 15.0.6, 256 bits)"), seen with this harness:
  * Spot on DIRECTIONAL lights: applied, exactly as for positional ones (cos_a = -L . D with
    L = normalize(position.xyz)). Directional light (0,0,1,0), n = (0,0,1), diffuse 0.5:
    cutoff 10, D = (0,0,1) (180 deg off) -> 0.0; D = (0,0,-1) -> 0.5; D 5 deg off, exponent 4
    -> 0.49243 = 0.5 cos(5)^4; D 15 deg off -> 0.0.
  * spot_direction IS normalised (Mesa keeps a normalised copy): D = (0.3,0,-1), (1.5,0,-5),
    (0.03,0,-0.1) all give 0.478913 = 0.5 / sqrt(1.09); length 0.2 at 20 deg, cutoff 10 -> 0.
    The cone test is strict, cos_a > cos(cutoff): exactly on the cutoff (30.000 deg) -> 0.
  * Shininess exactly 0: specular = s_m * s_i wherever n.L > 0 (also when n.H <= 0), so
    0^0 = 1 -- for directional lights and for positional lights whose attenuation is exactly
    (1, 0, 0) with cutoff 180 (s_m 0.3 -> 0.30000). QUIRK: if the light has an "att" term,
    i.e. attenuation != (1,0,0) (positional only; directional lights ignore attenuation) OR
    any spot cutoff != 180 (directional too), Mesa's ffvertex_prog feeds n.L as the exponent
    (its dots vector is n.L replicated when shininess is 0), so the factor is
    (n.L)^(n.L) instead of 1: n.L = 0.7071 -> 0.7826 (0.3 * att * 0.7826: kc=2 gave 0.11740,
    not 0.15; spot cutoff 45 gave 0.23480, not 0.3); n.L = 0.0995 -> 0.7948.
    Shininess 1e-6 already behaves per the spec (0.15000).
    QUIRK 2 (two-sided lighting): a BACK material with shininess exactly 0 under a plain
    directional light gets 0^0 = 1 only when the FRONT shininess is 0 too; with front
    shininess 10 Mesa drops the back side's specular where its n.H < 0 (0.0235 where the
    GL text gives 0.3243; seen in a fuzz run, no test relies on it).
  * n.L <= 0 kills the specular term (f_i gating) for every light kind and shininess:
    shininess 1, n.L < 0 with n.H = 0.634 -> 0.0; n.L = 0 exactly with n.H = 0.707 -> 0.0;
    n.L = 1e-3 -> 0.70746 (full highlight).
  * Feedback colours are float32, not 1/255 steps (0.84 -> 214.2/255), and are clamped to
    [0, 1]. Attenuation and spot scale the light's ambient term too (0.25 = 0.5 * 0.5).
"""

from __future__ import annotations

import os

os.environ["PYOPENGL_PLATFORM"] = "osmesa"

import numpy as np

DEFAULT_MATERIAL = dict(
    ambient=(0.2, 0.2, 0.2, 1.0),
    diffuse=(0.8, 0.8, 0.8, 1.0),
    specular=(0.0, 0.0, 0.0, 1.0),
    emission=(0.0, 0.0, 0.0, 1.0),
    shininess=0.0,
)
DEFAULT_LIGHT = dict(
    position=(0.0, 0.0, 1.0, 0.0),
    ambient=(0.0, 0.0, 0.0, 1.0),
    diffuse=(1.0, 1.0, 1.0, 1.0),
    specular=(1.0, 1.0, 1.0, 1.0),
    spot_direction=(0.0, 0.0, -1.0),
    spot_exponent=0.0,
    spot_cutoff=180.0,
    constant_attenuation=1.0,
    linear_attenuation=0.0,
    quadratic_attenuation=0.0,
)
DEFAULT_LIGHT_MODEL = dict(ambient=(0.2, 0.2, 0.2, 1.0), local_viewer=False, two_side=False)

_POINTS_PER_CHUNK = 4096  # feedback: 8 floats per GL_3D_COLOR point (token, xyz, rgba)
_FEEDBACK_VIEWPORT = 16  # framebuffer size bound while only feedback is used

_state = {"ctx": None, "buf": None, "error": None, "gl": None, "osmesa": None}


def _context(width: int, height: int):
    """Create (once) the OSMesa context and bind a fresh RGBA8 buffer of this size.

    Returns the bound uint8 buffer (bottom row first, as OSMesa and glReadPixels store it).
    """
    if _state["ctx"] is None:
        from OpenGL import GL, osmesa  # imported lazily so `available()` can report errors

        # RGBA colour, 24 depth bits, no stencil/accum, no shared context.
        ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 0, None)
        if not ctx:
            raise RuntimeError("OSMesaCreateContextExt returned NULL")
        _state.update(ctx=ctx, gl=GL, osmesa=osmesa)
    buf = np.zeros((height, width, 4), np.uint8)
    if not _state["osmesa"].OSMesaMakeCurrent(
        _state["ctx"], buf, _state["gl"].GL_UNSIGNED_BYTE, width, height
    ):
        raise RuntimeError("OSMesaMakeCurrent failed")
    _state["buf"] = buf  # keep it alive while it is the current drawing buffer
    _state["gl"].glViewport(0, 0, width, height)
    return buf


def available() -> bool:
    """True if an OSMesa context can be created (see unavailable_reason() otherwise)."""
    try:
        _context(_FEEDBACK_VIEWPORT, _FEEDBACK_VIEWPORT)
        return True
    except Exception as err:  # ImportError, missing libOSMesa, NULL context ...
        _state["error"] = f"{type(err).__name__}: {err}"
        return False


def unavailable_reason() -> str:
    return (
        ""
        if available()
        else (
            f"OSMesa is unavailable ({_state['error']}). Install the Debian package libosmesa6 "
            "and `pip install PyOpenGL`."
        )
    )


def gl_info() -> dict:
    _context(_FEEDBACK_VIEWPORT, _FEEDBACK_VIEWPORT)
    GL = _state["gl"]
    return {k: GL.glGetString(getattr(GL, "GL_" + k)).decode() for k in ("VERSION", "RENDERER")}


def _check_keys(d: dict, ref: dict, what: str):
    missing = sorted(set(ref) - set(d))
    if missing:
        raise ValueError(
            f"{what} lacks {missing}; start from mesa_reference.DEFAULT_{what.upper()}"
        )


def _f(v, n):
    """A float32 array of exactly n values (GL takes float vectors)."""
    v = np.asarray(v, np.float32).reshape(-1)
    if v.size != n:
        raise ValueError(f"expected {n} values, got {v.size}")
    return v


def _set_material(face, m: dict):
    GL = _state["gl"]
    _check_keys(m, DEFAULT_MATERIAL, "material")
    for key, pname in (
        ("ambient", GL.GL_AMBIENT),
        ("diffuse", GL.GL_DIFFUSE),
        ("specular", GL.GL_SPECULAR),
        ("emission", GL.GL_EMISSION),
    ):
        GL.glMaterialfv(face, pname, _f(m[key], 4))
    GL.glMaterialf(face, GL.GL_SHININESS, float(m["shininess"]))


def _set_lighting(material, lights, light_model, back_material=None):
    """Reset every colour-affecting state and set material, lights and light model.

    Lights are transformed by the modelview current at the call (the caller loads it).
    """
    GL = _state["gl"]
    if not 1 <= len(lights) <= 8:
        raise ValueError(f"1..8 lights, got {len(lights)}")
    for cap in (
        GL.GL_COLOR_MATERIAL,
        GL.GL_NORMALIZE,
        GL.GL_RESCALE_NORMAL,
        GL.GL_DITHER,
        GL.GL_BLEND,
        GL.GL_FOG,
        GL.GL_TEXTURE_2D,
        GL.GL_ALPHA_TEST,
        GL.GL_CULL_FACE,
        GL.GL_MULTISAMPLE,
    ):
        GL.glDisable(cap)
    GL.glEnable(GL.GL_LIGHTING)
    _check_keys(light_model, DEFAULT_LIGHT_MODEL, "light_model")
    GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, _f(light_model["ambient"], 4))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, int(bool(light_model["local_viewer"])))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, int(bool(light_model["two_side"])))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL, GL.GL_SINGLE_COLOR)
    _set_material(GL.GL_FRONT_AND_BACK, material)
    if back_material is not None:
        _set_material(GL.GL_BACK, back_material)
    for i in range(8):
        li = GL.GL_LIGHT0 + i
        if i >= len(lights):
            GL.glDisable(li)
            continue
        L = lights[i]
        _check_keys(L, DEFAULT_LIGHT, "light")
        GL.glEnable(li)
        for key, pname, n in (
            ("position", GL.GL_POSITION, 4),
            ("ambient", GL.GL_AMBIENT, 4),
            ("diffuse", GL.GL_DIFFUSE, 4),
            ("specular", GL.GL_SPECULAR, 4),
            ("spot_direction", GL.GL_SPOT_DIRECTION, 3),
        ):
            GL.glLightfv(li, pname, _f(L[key], n))
        for key, pname in (
            ("spot_exponent", GL.GL_SPOT_EXPONENT),
            ("spot_cutoff", GL.GL_SPOT_CUTOFF),
            ("constant_attenuation", GL.GL_CONSTANT_ATTENUATION),
            ("linear_attenuation", GL.GL_LINEAR_ATTENUATION),
            ("quadratic_attenuation", GL.GL_QUADRATIC_ATTENUATION),
        ):
            GL.glLightf(li, pname, float(L[key]))


def _load(mode, m):
    GL = _state["gl"]
    GL.glMatrixMode(mode)
    # Math order (clip = P @ MV @ v) is row-major; GL reads column-major, so pass M^T.
    GL.glLoadMatrixd(np.ascontiguousarray(np.asarray(m, np.float64).reshape(4, 4).T))


def mesa_vertex_colors(positions, normals, material, lights, light_model) -> np.ndarray:
    """Per-vertex lit RGBA from Mesa's fixed-function pipeline, (N, 4) float64.

    positions, normals: (N, 3) in EYE space (modelview and projection are identity, so the
    light positions/directions are eye space too). Normals are used as given (GL_NORMALIZE
    off): pass unit normals. Feedback mode only reports points that survive clipping, and
    the projection is identity, so every position must lie inside the cube [-1, 1]^3
    (checked; ValueError otherwise). Colours come back as floats, not quantised to 1/255.
    """
    P = np.asarray(positions, np.float32).reshape(-1, 3)
    Nrm = np.asarray(normals, np.float32).reshape(-1, 3)
    if P.shape != Nrm.shape:
        raise ValueError(f"positions {P.shape} and normals {Nrm.shape} differ")
    if np.any(np.abs(P) > 1.0):
        raise ValueError(
            "positions must lie inside [-1, 1]^3 (identity projection, "
            "feedback drops clipped points)"
        )
    _context(_FEEDBACK_VIEWPORT, _FEEDBACK_VIEWPORT)
    GL = _state["gl"]
    from OpenGL.raw.GL.VERSION.GL_1_0 import glFeedbackBuffer, glRenderMode  # raw: no copies

    identity = np.eye(4)
    _load(GL.GL_PROJECTION, identity)
    _load(GL.GL_MODELVIEW, identity)
    _set_lighting(material, lights, light_model)
    GL.glShadeModel(GL.GL_SMOOTH)
    GL.glPointSize(1.0)
    GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
    GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
    out = np.empty((len(P), 4))
    fb = np.zeros(8 * _POINTS_PER_CHUNK, np.float32)
    for start in range(0, len(P), _POINTS_PER_CHUNK):
        p = np.ascontiguousarray(P[start : start + _POINTS_PER_CHUNK])
        n = np.ascontiguousarray(Nrm[start : start + _POINTS_PER_CHUNK])
        GL.glVertexPointer(3, GL.GL_FLOAT, 0, p)
        GL.glNormalPointer(GL.GL_FLOAT, 0, n)
        glFeedbackBuffer(fb.size, GL.GL_3D_COLOR, fb)
        glRenderMode(GL.GL_FEEDBACK)
        GL.glDrawArrays(GL.GL_POINTS, 0, len(p))
        count = glRenderMode(GL.GL_RENDER)
        rec = fb[: max(count, 0)].reshape(-1, 8)
        if count != 8 * len(p) or np.any(rec[:, 0] != GL.GL_POINT_TOKEN):
            raise RuntimeError(f"feedback returned {count} floats for {len(p)} points")
        # Window x = (x_ndc + 1) * W / 2 must match the input: the order is preserved.
        if not np.allclose(rec[:, 1], (p[:, 0] + 1) * _FEEDBACK_VIEWPORT / 2, atol=1e-3):
            raise RuntimeError("feedback points out of order")
        out[start : start + len(p)] = rec[:, 4:8]
    GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
    GL.glDisableClientState(GL.GL_NORMAL_ARRAY)
    return out


def mesa_render_frame(
    vertices,
    faces,
    vertex_normals,
    model_view,
    projection,
    width,
    height,
    material,
    lights,
    light_model,
    shade_model="smooth",
    cull=None,
    front_face="ccw",
    background=(0.0, 0.0, 0.0, 0.0),
    lights_space="eye",
    face_normals=None,
    back_material=None,
    normalize=False,
) -> np.ndarray:
    """Render a triangle mesh with Mesa; (H, W, 4) float64 in [0, 1], row 0 = TOP.

    vertices (V, 3) and normals are object space; clip = projection @ model_view @ v.
    Normals per corner: face_normals[f] for every corner of face f when given (use with
    "flat"), else vertex_normals[faces[f, k]]; if both are None, the geometric face normal
    normalize((v1 - v0) x (v2 - v0)) of each face. lights_space "eye": lights are set under
    an identity modelview; "world": under model_view (transformed by it, as GL does).
    Read back with glReadPixels(GL_RGBA, GL_UNSIGNED_BYTE) from an RGBA8 buffer, / 255.
    normalize=True enables GL_NORMALIZE (needed if model_view scales).
    """
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    if face_normals is not None:
        corner_n = np.repeat(np.asarray(face_normals, np.float64).reshape(-1, 1, 3), 3, axis=1)
    elif vertex_normals is not None:
        corner_n = np.asarray(vertex_normals, np.float64).reshape(-1, 3)[F]
    else:
        fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        corner_n = np.repeat(fn[:, None, :], 3, axis=1)
    _context(int(width), int(height))
    GL = _state["gl"]

    _load(GL.GL_PROJECTION, projection)
    if lights_space == "eye":
        _load(GL.GL_MODELVIEW, np.eye(4))
    elif lights_space == "world":
        _load(GL.GL_MODELVIEW, model_view)
    else:
        raise ValueError(f"lights_space must be 'eye' or 'world', got {lights_space!r}")
    _set_lighting(material, lights, light_model, back_material)
    _load(GL.GL_MODELVIEW, model_view)
    if normalize:
        GL.glEnable(GL.GL_NORMALIZE)
    GL.glShadeModel({"smooth": GL.GL_SMOOTH, "flat": GL.GL_FLAT}[shade_model])
    GL.glFrontFace({"ccw": GL.GL_CCW, "cw": GL.GL_CW}[front_face])
    if cull is not None:
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glCullFace(
            {"back": GL.GL_BACK, "front": GL.GL_FRONT, "front_and_back": GL.GL_FRONT_AND_BACK}[cull]
        )
    GL.glEnable(GL.GL_DEPTH_TEST)
    GL.glDepthFunc(GL.GL_LESS)
    GL.glDepthMask(GL.GL_TRUE)
    GL.glClearDepth(1.0)
    GL.glClearColor(*(float(c) for c in background))
    GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)

    GL.glBegin(GL.GL_TRIANGLES)
    for f in range(len(F)):
        for k in range(3):
            GL.glNormal3d(*corner_n[f, k])
            GL.glVertex3d(*V[F[f, k]])
    GL.glEnd()
    GL.glFinish()

    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
    raw = GL.glReadPixels(0, 0, int(width), int(height), GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
    img = np.frombuffer(raw, np.uint8).reshape(int(height), int(width), 4)
    return img[::-1].astype(np.float64) / 255.0  # glReadPixels' row 0 is the bottom


def _probe(light, material, n=(0.0, 0.0, 1.0), v=(0.0, 0.0, 0.0)):
    """Red channel at one vertex, no global ambient: the numbers quoted in the docstring."""
    n = np.asarray(n, np.float64) / np.linalg.norm(n)
    lm = dict(DEFAULT_LIGHT_MODEL, ambient=(0.0, 0.0, 0.0, 1.0))
    return mesa_vertex_colors(
        [v], [n], {**DEFAULT_MATERIAL, **material}, [{**DEFAULT_LIGHT, **light}], lm
    )[0, 0]


if __name__ == "__main__":
    if not available():
        raise SystemExit(unavailable_reason())
    print(gl_info())
    black = (0.0, 0.0, 0.0, 1.0)
    diff = dict(ambient=black, diffuse=(0.5, 0.5, 0.5, 1.0))
    spec0 = dict(ambient=black, diffuse=black, specular=(0.3, 0.3, 0.3, 1.0), shininess=0.0)
    spec1 = dict(spec0, specular=(1.0, 1.0, 1.0, 1.0), shininess=1.0)

    def off(deg, length=1.0):  # a spot direction `deg` degrees away from -z
        return (length * np.sin(np.radians(deg)), 0.0, -length * np.cos(np.radians(deg)))

    checks = [  # (what, measured, expected by the contract / as noted)
        (
            "directional spot, D opposite",
            _probe(dict(spot_cutoff=10, spot_direction=(0, 0, 1)), diff),
            0.0,
        ),
        (
            "directional spot, 5 deg, exp 4",
            _probe(dict(spot_cutoff=10, spot_exponent=4, spot_direction=off(5)), diff),
            0.5 * np.cos(np.radians(5)) ** 4,
        ),
        (
            "spot D unnormalised (x5)",
            _probe(
                dict(
                    position=(0, 0, 1, 1),
                    spot_cutoff=90,
                    spot_exponent=1,
                    spot_direction=(1.5, 0, -5),
                ),
                diff,
            ),
            0.5 / np.sqrt(1.09),
        ),
        (
            "spot D length 0.2, 20 deg, cutoff 10",
            _probe(dict(position=(0, 0, 1, 1), spot_cutoff=10, spot_direction=off(20, 0.2)), diff),
            0.0,
        ),
        (
            "on the cutoff (30 deg)",
            _probe(dict(position=(0, 0, 1, 1), spot_cutoff=30, spot_direction=off(30)), diff),
            "0 (strict)",
        ),
        ("shininess 0, directional", _probe(dict(position=(1, 0, 1, 0)), spec0), 0.3),
        (
            "shininess 0, directional, n.H < 0",
            _probe(dict(position=(1, 0, 0, 0)), spec0, n=(0.1, 0, -1)),
            0.3,
        ),
        ("shininess 0, positional (1,0,0)", _probe(dict(position=(1, 0, 1, 1)), spec0), 0.3),
        (
            "shininess 0, positional kc=2",
            _probe(dict(position=(1, 0, 1, 1), constant_attenuation=2), spec0),
            f"0.15 by spec; quirk 0.15*nL^nL = {0.15 * np.sqrt(0.5) ** np.sqrt(0.5):.5f}",
        ),
        (
            "shininess 0, directional spot 45",
            _probe(dict(position=(1, 0, 1, 0), spot_cutoff=45, spot_direction=(-1, 0, -1)), spec0),
            f"0.3 by spec; quirk {0.3 * np.sqrt(0.5) ** np.sqrt(0.5):.5f}",
        ),
        (
            "shininess 1e-6, positional kc=2",
            _probe(
                dict(position=(1, 0, 1, 1), constant_attenuation=2), dict(spec0, shininess=1e-6)
            ),
            0.15,
        ),
        ("specular, n.L < 0", _probe(dict(position=(1, 0, -0.2, 0)), spec1), 0.0),
        ("specular, n.L = 0", _probe(dict(position=(1, 0, 0, 0)), spec1), 0.0),
        (
            "attenuated + spot ambient",
            _probe(
                dict(
                    position=(0, 0, 1, 1),
                    ambient=(1, 1, 1, 1),
                    specular=black,
                    diffuse=black,
                    constant_attenuation=2,
                    spot_cutoff=30,
                ),
                dict(ambient=(0.5, 0.5, 0.5, 1)),
            ),
            0.25,
        ),
        ("clamped (emission 2)", _probe(dict(), dict(emission=(2, 2, 2, 1))), 1.0),
    ]
    for what, got, want in checks:
        print(f"{what:40s} mesa {got:.6f}   expected {want}")
