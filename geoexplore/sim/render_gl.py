"""The fast renderer: moderngl on a headless EGL context (Mesa llvmpipe where there is no GPU).

One draw call renders the whole world into two attachments, an 8-bit grey
image and a float32 z-depth image, which are read back to numpy. The
projection reproduces the camera's K exactly under OpenCV's pixel-centre
convention: with window x = u + 0.5 at pixel centres,
``x_ndc = (2 (u + 0.5) / W) − 1`` and ``u = fx X/Z + cx`` give
``x_clip = (2 fx / W) X + ((2 cx + 1) / W − 1) Z`` with ``w_clip = Z``
(and the same for y). Image row 0 maps to NDC y = −1, which is the first row
``glReadPixels`` returns, so no flip is needed.

Textures are a mipmapped ``sampler2DArray`` (one layer per material) sampled
once per fragment, trilinearly (llvmpipe spends about 5 ms of CPU per
full-frame texture lookup, so one lookup is what keeps 150 frames/s).
Closed worlds are drawn with back faces culled and small objects first
(:func:`draw_order`), so the early depth test skips most hidden fragments.
Every OpenGL object belongs to one renderer instance and is released by
:meth:`GLRenderer.close`; nothing GL lives at module scope.
"""

import logging

import numpy as np

from geoexplore.errors import SimError
from geoexplore.geometry import PinholeCamera, invert
from geoexplore.sim.renderer import RenderedFrame, check_pose

log = logging.getLogger(__name__)

NEAR = 0.02  # metres

_VERTEX = """
#version 330
uniform mat4 T_cam_world;
uniform vec4 intr;   // fx, fy, cx, cy
uniform vec4 img;    // W, H, near, far
in vec3 in_pos;
in vec2 in_uv;
in vec3 in_attr;     // layer, shade, sky
out vec2 v_uv;
out float v_z;
flat out vec3 v_attr;
void main() {
    vec3 pc = (T_cam_world * vec4(in_pos, 1.0)).xyz;
    float Z = pc.z;
    float n = img.z;
    float f = img.w;
    gl_Position = vec4(2.0 * intr.x / img.x * pc.x + ((2.0 * intr.z + 1.0) / img.x - 1.0) * Z,
                       2.0 * intr.y / img.y * pc.y + ((2.0 * intr.w + 1.0) / img.y - 1.0) * Z,
                       (f + n) / (f - n) * Z - 2.0 * f * n / (f - n),
                       Z);
    v_uv = in_uv;
    v_z = Z;
    v_attr = in_attr;
}
"""

_FRAGMENT = """
#version 330
uniform sampler2DArray tex;
in vec2 v_uv;
in float v_z;
flat in vec3 v_attr;
layout(location = 0) out float grey;
layout(location = 1) out float depth;
void main() {
    grey = clamp(texture(tex, vec3(v_uv, v_attr.x)).r * v_attr.y, 0.0, 1.0);
    depth = v_attr.z > 0.5 ? 0.0 : v_z;
}
"""


class GLUnavailableError(RuntimeError):
    """No OpenGL 3.3 context could be created (no EGL, no Mesa, ...)."""


def draw_order(world) -> np.ndarray:
    """Face order for drawing: objects by increasing surface area, the sky box last.

    Small objects usually stand in front of big walls and ground, so drawing
    them first lets the early depth test reject the hidden parts of the big
    surfaces before they are textured (less overdraw, fewer texture lookups).
    """
    s = world.surfaces
    area = np.asarray(world.mesh.area_faces)
    obj_area = np.bincount(s.face_object, weights=area)
    key = obj_area[s.face_object] + np.where(s.face_is_sky, np.inf, 0.0)
    return np.argsort(key, kind="stable")


def _corner_arrays(world) -> np.ndarray:
    """Interleaved per-corner vertex data (3F, 8) float32 in draw order: position, uv (tiles), layer, shade, sky."""
    order = draw_order(world)
    V = np.asarray(world.mesh.vertices, np.float64)
    F = np.asarray(world.mesh.faces)[order]
    s = world.surfaces
    P = V[F]  # (F, 3, 3)
    # uv = M[:, :3] p + M[:, 3], per corner, in float64 before the cast
    M = s.face_uv[order]
    uv = np.einsum("fij,fkj->fki", M[:, :, :3], P) + M[:, None, :, 3]
    attr = np.stack([s.face_material[order].astype(np.float64), s.face_shade[order],
                     s.face_is_sky[order].astype(np.float64)], 1)
    attr = np.repeat(attr[:, None, :], 3, axis=1)
    # texture offsets reach ~100 tiles: float32 keeps ~1e-5 tile (sub-texel) precision there
    return np.concatenate([P, uv, attr], axis=2).reshape(-1, 8).astype(np.float32)


class GLRenderer:
    """moderngl renderer of a world for one pinhole camera.

    Parameters
    ----------
    world : World
    camera : PinholeCamera
        Ideal pinhole (distortion is not rendered).
    anisotropy : float
        Anisotropic filtering level (1 = plain trilinear, which the ray caster reproduces).
    texture_filter : {"trilinear", "nearest"}
        ``nearest`` point-samples the full-resolution texture: it aliases (flickers under
        motion) and exists only to show why the default filters.
    """

    def __init__(self, world, camera: PinholeCamera, anisotropy: float = 1.0, texture_filter: str = "trilinear"):
        if texture_filter not in ("trilinear", "nearest"):
            raise SimError(f"texture_filter must be 'trilinear' or 'nearest', got {texture_filter!r}")
        if not (np.isfinite(anisotropy) and anisotropy >= 1.0):
            raise SimError(f"anisotropy must be >= 1, got {anisotropy!r}")
        try:
            import moderngl
        except ImportError as exc:
            raise GLUnavailableError(f"moderngl is not installed ({exc})") from None
        self.camera = camera
        self.world = world
        try:
            self._ctx = moderngl.create_standalone_context(backend="egl", require=330)
        except Exception as exc:  # moderngl raises plain Exception when EGL/Mesa is missing
            raise GLUnavailableError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
        try:
            with self._ctx:  # make this context current: several renderers may live in one process
                self._setup(world, camera, anisotropy, texture_filter)
        except Exception:
            self.close()
            raise

    def _setup(self, world, camera, anisotropy, texture_filter):
        import moderngl

        ctx = self._ctx
        w, h = camera.width, camera.height
        self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        data = _corner_arrays(world)
        self._vbo = ctx.buffer(data.tobytes())
        self._vao = ctx.vertex_array(self._prog, [(self._vbo, "3f 2f 3f", "in_pos", "in_uv", "in_attr")])
        stack = world.texture_stack()
        n_layers, size, _ = stack.shape
        self._tex = ctx.texture_array((size, size, n_layers), 1, data=np.ascontiguousarray(stack).tobytes())
        self._tex.build_mipmaps()
        if texture_filter == "trilinear":
            self._tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        else:
            self._tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._tex.repeat_x = self._tex.repeat_y = True
        self._tex.anisotropy = float(anisotropy)
        self._grey_rb = ctx.renderbuffer((w, h), components=1, dtype="f1")
        self._depth_rb = ctx.renderbuffer((w, h), components=1, dtype="f4")
        self._zbuf = ctx.depth_renderbuffer((w, h))
        self._fbo = ctx.framebuffer(color_attachments=[self._grey_rb, self._depth_rb], depth_attachment=self._zbuf)
        far = 4.0 * float(np.linalg.norm(np.ptp(np.asarray(world.mesh.bounds), axis=0))) + 10.0
        uniforms = {
            "intr": (camera.fx, camera.fy, camera.cx, camera.cy),
            "img": (float(w), float(h), NEAR, far),
            "tex": 0,
        }
        for name, value in uniforms.items():
            if name in self._prog:  # the GLSL compiler drops uniforms a shader variant does not use
                self._prog[name].value = value
        self._cull = bool(world.surfaces.closed)
        self._grey_buf = bytearray(w * h)
        self._depth_buf = bytearray(w * h * 4)

    @property
    def closed(self) -> bool:
        return getattr(self, "_ctx", None) is None

    def render(self, T_world_cam) -> RenderedFrame:
        """Render grey + depth for a camera at ``T_world_cam`` (4, 4)."""
        if self.closed:
            raise SimError("renderer is closed")
        T_cw = invert(check_pose(T_world_cam))
        with self._ctx:  # GL calls go to the current context; another renderer may have switched it
            return self._render(T_cw)

    def _render(self, T_cw) -> RenderedFrame:
        import moderngl

        ctx = self._ctx
        w, h = self.camera.width, self.camera.height
        self._fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        if self._cull:
            # faces wind counter-clockwise seen from outside; image row 0 at NDC y = -1 mirrors
            # the window, so outside-facing triangles arrive clockwise
            ctx.front_face = "cw"
            ctx.cull_face = "back"
            ctx.enable(moderngl.CULL_FACE)
        else:
            ctx.disable(moderngl.CULL_FACE)
        self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        # GL matrices are column-major: pass the transpose's bytes
        self._prog["T_cam_world"].write(np.ascontiguousarray(T_cw.T, dtype=np.float32).tobytes())
        self._tex.use(0)
        self._vao.render(moderngl.TRIANGLES)
        self._fbo.read_into(self._grey_buf, components=1, attachment=0, dtype="f1", alignment=1)
        self._fbo.read_into(self._depth_buf, components=1, attachment=1, dtype="f4", alignment=1)
        grey = np.frombuffer(self._grey_buf, np.uint8).reshape(h, w).copy()
        depth = np.frombuffer(self._depth_buf, np.float32).reshape(h, w).copy()
        return RenderedFrame(grey, depth)

    def close(self) -> None:
        """Release every GL object and the context (idempotent)."""
        ctx = getattr(self, "_ctx", None)
        if ctx is None:
            return
        with ctx:
            for name in ("_fbo", "_zbuf", "_depth_rb", "_grey_rb", "_tex", "_vao", "_vbo", "_prog"):
                obj = getattr(self, name, None)
                if obj is not None:
                    obj.release()
                    setattr(self, name, None)
        ctx.release()
        self._ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
