"""Headless rendering of textured triangle meshes with moderngl on EGL (works on Mesa llvmpipe, no GPU).

This module knows nothing of rooms, scenes or files: it draws static and
moving textured triangles seen from a pinhole camera and returns RGB and depth.

Conventions (the data layer's):

- a camera pose is a 4x4 **camera-to-world** matrix whose camera frame is the
  OpenCV / TUM one: x right, y down, z forward (the optical axis);
- intrinsics are a 3x3 ``K`` in pixels with the centre of pixel ``(u, v)`` at
  integer coordinates, so a camera-frame point ``(X, Y, Z)`` lands at
  ``u = fx X / Z + cx``, ``v = fy Y / Z + cy``; image row 0 is the top row;
- depth is the camera-frame ``Z`` of the surface in metres (what RGB-D sensors
  and TUM depth images store), 0 where nothing was drawn.

The projection is done in the vertex shader directly from ``K`` (no OpenGL
view conventions leak out), and rows are laid out so that the framebuffer's
first row is image row 0: no flip after reading. Depth comes from a second,
float32 colour attachment holding the interpolated camera ``Z`` (exact, not the
non-linear depth buffer).

Textures are RGB uint8 images of any size, resized to one square size and
stacked into a texture array with mipmaps; every vertex names its layer and
carries an RGB tint (grey photographs can be coloured). Lighting is an ambient
term plus one point light with distance fall-off.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from jlaw_gtsam.core.errors import JlawError

#: floats per vertex: position (3), normal (3), uv (2), texture layer (1), tint (3)
VERTEX_FLOATS = 12

_VERTEX_SHADER = """
#version 330
uniform mat4 model;
uniform mat4 world_to_cam;
uniform vec4 proj;        // ax, bx, ay, by: x_clip = ax X + bx Z, y_clip = ay Y + by Z
uniform vec2 zmap;        // z_clip = zmap.x Z + zmap.y
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in float in_layer;
in vec3 in_tint;
out vec3 v_world;
out vec3 v_normal;
out vec3 v_uvl;
out vec3 v_tint;
out float v_z;
void main() {
    vec4 pw = model * vec4(in_pos, 1.0);
    vec4 pc = world_to_cam * pw;
    gl_Position = vec4(proj.x * pc.x + proj.y * pc.z, proj.z * pc.y + proj.w * pc.z,
                       zmap.x * pc.z + zmap.y, pc.z);
    v_world = pw.xyz;
    v_normal = mat3(model) * in_normal;
    v_uvl = vec3(in_uv, in_layer);
    v_tint = in_tint;
    v_z = pc.z;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2DArray textures;
uniform vec3 light_pos;
uniform vec3 light_params;   // ambient, diffuse gain, fall-off distance
in vec3 v_world;
in vec3 v_normal;
in vec3 v_uvl;
in vec3 v_tint;
in float v_z;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
void main() {
    vec3 albedo = texture(textures, v_uvl).rgb * v_tint;
    vec3 to_light = light_pos - v_world;
    float dist = length(to_light);
    float lambert = max(dot(normalize(v_normal), to_light / dist), 0.0);
    float falloff = 1.0 / (1.0 + (dist * dist) / (light_params.z * light_params.z));
    float shade = light_params.x + light_params.y * lambert * falloff;
    out_color = vec4(clamp(albedo * shade, 0.0, 1.0), 1.0);
    out_depth = v_z;
}
"""

# Supersampling resolve: one fragment per output pixel averages its s x s block of colour samples and takes
# the depth at the block centre (odd s) or the harmonic mean of the 2 x 2 samples around it (even s).
_RESOLVE_VERTEX = """
#version 330
void main() {
    vec2 p = vec2((gl_VertexID == 1) ? 3.0 : -1.0, (gl_VertexID == 2) ? 3.0 : -1.0);
    gl_Position = vec4(p, 0.0, 1.0);
}
"""

_RESOLVE_FRAGMENT = """
#version 330
uniform sampler2D fine_color;
uniform sampler2D fine_depth;
uniform int s;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
void main() {
    ivec2 base = ivec2(gl_FragCoord.xy) * s;
    vec4 acc = vec4(0.0);
    for (int j = 0; j < s; ++j)
        for (int i = 0; i < s; ++i)
            acc += texelFetch(fine_color, base + ivec2(i, j), 0);
    out_color = acc / float(s * s);
    if (s % 2 == 1) {
        out_depth = texelFetch(fine_depth, base + ivec2(s / 2, s / 2), 0).r;
    } else {
        float inv = 0.0;
        bool empty = false;
        for (int j = s / 2 - 1; j <= s / 2; ++j)
            for (int i = s / 2 - 1; i <= s / 2; ++i) {
                float z = texelFetch(fine_depth, base + ivec2(i, j), 0).r;
                empty = empty || z <= 0.0;
                inv += 1.0 / max(z, 1e-30);
            }
        out_depth = empty ? 0.0 : 4.0 / inv;
    }
}
"""

_CONTEXT = None


def _moderngl():
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise JlawError("rendering needs the 'moderngl' package (pip install moderngl)") from exc
    return moderngl


def create_context() -> Any:
    """A standalone headless OpenGL 3.3+ context on EGL; `JlawError` with the reason if there is none."""
    moderngl = _moderngl()
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # noqa: BLE001 - moderngl/glcontext raise plain Exceptions
        raise JlawError(
            f"headless rendering needs OpenGL 3.3 through EGL (e.g. Mesa's llvmpipe: "
            f"apt-get install libegl1 libgl1-mesa-dri), none could be created: "
            f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from exc
    if ctx.version_code < 330:
        ctx.release()
        raise JlawError(
            f"headless rendering needs OpenGL 3.3, EGL gave {ctx.version_code // 100}.{ctx.version_code % 100 // 10}"
        )
    return ctx


def shared_context() -> Any:
    """One context per process, created on first use (EGL contexts are cheap to share, costly to make)."""
    global _CONTEXT
    if _CONTEXT is None:
        _CONTEXT = create_context()
    return _CONTEXT


def egl_available() -> tuple[bool, str]:
    """(True, renderer name) if headless rendering works here, else (False, the reason)."""
    try:
        ctx = shared_context()
    except JlawError as exc:
        return False, str(exc)
    return True, ctx.info.get("GL_RENDERER", "unknown")


@dataclass
class Mesh:
    """Non-indexed triangles: ``vertices`` is (3 * n_triangles, VERTEX_FLOATS) float32."""

    vertices: np.ndarray

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        if v.ndim != 2 or v.shape[1] != VERTEX_FLOATS or v.shape[0] % 3:
            raise JlawError(f"mesh vertices must be (3k, {VERTEX_FLOATS}), got {v.shape}")
        if not np.isfinite(v).all():
            raise JlawError("mesh vertices contain NaN or Inf")
        self.vertices = v

    @staticmethod
    def concat(meshes: Sequence[Mesh]) -> Mesh:
        if not meshes:
            return Mesh(np.zeros((0, VERTEX_FLOATS), np.float32))
        return Mesh(np.concatenate([m.vertices for m in meshes]))

    @property
    def triangles(self) -> int:
        return self.vertices.shape[0] // 3


def quad(
    corners: np.ndarray,
    normal: np.ndarray,
    layer: int,
    tint=(1.0, 1.0, 1.0),
    uv_repeat: tuple[float, float] = (1.0, 1.0),
) -> Mesh:
    """A textured quad from 4 corners in order top-left, top-right, bottom-right, bottom-left.

    The texture's first row (the top of a photograph) goes along the top edge;
    ``uv_repeat`` tiles it that many times across and down.
    """
    c = np.asarray(corners, float).reshape(4, 3)
    ru, rv = uv_repeat
    uv = np.array([[0, 0], [ru, 0], [ru, rv], [0, rv]], float)
    order = [0, 1, 2, 0, 2, 3]
    rows = np.zeros((6, VERTEX_FLOATS))
    rows[:, 0:3] = c[order]
    rows[:, 3:6] = np.asarray(normal, float) / np.linalg.norm(normal)
    rows[:, 6:8] = uv[order]
    rows[:, 8] = layer
    rows[:, 9:12] = tint
    return Mesh(rows)


def box(
    size: Sequence[float],
    layers: Sequence[int] | int,
    tints=None,
    inward: bool = False,
    uv_repeat: Sequence[tuple[float, float]] | None = None,
) -> Mesh:
    """An axis-aligned box centred on the origin, one texture layer per face.

    Faces in order +x, -x, +y, -y, +z (top), -z (bottom). Side faces show their
    texture upright (top row towards +z). ``inward=True`` makes the normals
    point inside (a room seen from within).
    """
    hx, hy, hz = np.asarray(size, float) / 2
    layers = [layers] * 6 if np.isscalar(layers) else list(layers)
    tints = [(1.0, 1.0, 1.0)] * 6 if tints is None else list(tints)
    uv_repeat = [(1.0, 1.0)] * 6 if uv_repeat is None else list(uv_repeat)
    if len(layers) != 6 or len(tints) != 6 or len(uv_repeat) != 6:
        raise JlawError("a box needs 6 layers, tints and uv repeats (+x, -x, +y, -y, +z, -z)")
    s = -1.0 if inward else 1.0
    faces = [
        # corners seen from outside: top-left, top-right, bottom-right, bottom-left
        ([[hx, -hy, hz], [hx, hy, hz], [hx, hy, -hz], [hx, -hy, -hz]], [1, 0, 0]),
        ([[-hx, hy, hz], [-hx, -hy, hz], [-hx, -hy, -hz], [-hx, hy, -hz]], [-1, 0, 0]),
        ([[hx, hy, hz], [-hx, hy, hz], [-hx, hy, -hz], [hx, hy, -hz]], [0, 1, 0]),
        ([[-hx, -hy, hz], [hx, -hy, hz], [hx, -hy, -hz], [-hx, -hy, -hz]], [0, -1, 0]),
        ([[-hx, hy, hz], [hx, hy, hz], [hx, -hy, hz], [-hx, -hy, hz]], [0, 0, 1]),
        ([[-hx, -hy, -hz], [hx, -hy, -hz], [hx, hy, -hz], [-hx, hy, -hz]], [0, 0, -1]),
    ]
    return Mesh.concat(
        [quad(np.array(c), s * np.array(n, float), layers[k], tints[k], uv_repeat[k]) for k, (c, n) in enumerate(faces)]
    )


def transform_mesh(mesh: Mesh, T: np.ndarray) -> Mesh:
    """The mesh moved by the rigid transform ``T`` (positions and normals)."""
    v = mesh.vertices.astype(np.float64).copy()
    v[:, 0:3] = v[:, 0:3] @ T[:3, :3].T + T[:3, 3]
    v[:, 3:6] = v[:, 3:6] @ T[:3, :3].T
    return Mesh(v)


def _texture_stack(textures: Sequence[np.ndarray], size: int) -> np.ndarray:
    from PIL import Image

    layers = []
    for k, tex in enumerate(textures):
        a = np.asarray(tex)
        if a.ndim == 2:
            a = np.repeat(a[:, :, None], 3, axis=2)
        if a.ndim != 3 or a.shape[2] not in (3, 4) or a.dtype != np.uint8:
            raise JlawError(
                f"texture {k} must be a uint8 (H, W), (H, W, 3) or (H, W, 4) image, got {a.dtype} {a.shape}"
            )
        img = Image.fromarray(np.ascontiguousarray(a[:, :, :3]))
        if img.size != (size, size):
            img = img.resize((size, size), Image.Resampling.LANCZOS)
        layers.append(np.asarray(img, np.uint8))
    return np.ascontiguousarray(np.stack(layers))


class Renderer:
    """Draws static meshes plus moving ones, each moving mesh placed by its own 4x4 pose per frame.

    ``K`` is the 3x3 pinhole matrix for a ``width`` x ``height`` image.
    ``supersample`` renders at that many times the resolution and box-filters
    RGB down (anti-aliasing); depth is the sub-sample at each pixel's centre
    for odd factors, and for even ones the harmonic mean of the four around it
    (exact on planes, a mixed value across depth edges as in real sensors).
    """

    def __init__(
        self,
        width: int,
        height: int,
        K: np.ndarray,
        textures: Sequence[np.ndarray],
        static: Mesh,
        moving: Sequence[Mesh] = (),
        *,
        light_pos=(0.0, 0.0, 2.5),
        ambient: float = 0.45,
        diffuse: float = 0.75,
        falloff: float = 6.0,
        near: float = 0.05,
        far: float = 100.0,
        supersample: int = 1,
        texture_size: int = 256,
        anisotropy: float = 1.0,
        context=None,
    ):
        if int(width) < 1 or int(height) < 1:
            raise JlawError(f"image size must be positive, got {width}x{height}")
        if int(supersample) < 1:
            raise JlawError(f"supersample must be at least 1, got {supersample}")
        K = np.asarray(K, float)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise JlawError(f"K must be a finite 3x3 pinhole matrix with positive focal lengths, got {K.tolist()}")
        if not 0 < near < far:
            raise JlawError(f"need 0 < near < far, got near={near}, far={far}")
        if not textures:
            raise JlawError("the renderer needs at least one texture")
        moderngl = _moderngl()
        self.width, self.height, self.supersample = int(width), int(height), int(supersample)
        self.K = K
        self.near, self.far = float(near), float(far)
        self.ctx = context if context is not None else shared_context()
        ctx = self.ctx
        s = self.supersample
        W, H = self.width * s, self.height * s
        # pixel centres of the fine grid: u_fine = s * u + (s - 1) / 2
        fx, fy = K[0, 0] * s, K[1, 1] * s
        cx, cy = K[0, 2] * s + (s - 1) / 2, K[1, 2] * s + (s - 1) / 2
        self._proj = (2 * fx / W, 2 * (cx + 0.5) / W - 1, 2 * fy / H, 2 * (cy + 0.5) / H - 1)
        self._zmap = ((far + near) / (far - near), -2 * far * near / (far - near))
        self.prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        stack = _texture_stack(textures, int(texture_size))
        self.texture = ctx.texture_array((stack.shape[2], stack.shape[1], stack.shape[0]), 3, stack.tobytes())
        self.texture.repeat_x = self.texture.repeat_y = True
        self.texture.build_mipmaps()
        self.texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self.texture.anisotropy = float(anisotropy)
        self.color = ctx.texture((W, H), 4)
        self.zbuf = ctx.texture((W, H), 1, dtype="f4")
        for tex in (self.color, self.zbuf):
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.depth = ctx.depth_renderbuffer((W, H))
        self.fbo = ctx.framebuffer(color_attachments=[self.color, self.zbuf], depth_attachment=self.depth)
        self._resolve = None
        if s > 1:
            self._out_color = ctx.renderbuffer((self.width, self.height), components=4)
            self._out_z = ctx.renderbuffer((self.width, self.height), components=1, dtype="f4")
            self._out_fbo = ctx.framebuffer(color_attachments=[self._out_color, self._out_z])
            self._resolve = ctx.program(vertex_shader=_RESOLVE_VERTEX, fragment_shader=_RESOLVE_FRAGMENT)
            self._resolve["fine_color"].value = 1
            self._resolve["fine_depth"].value = 2
            self._resolve["s"].value = s
            self._resolve_vao = ctx.vertex_array(self._resolve, [])
        fmt = "3f 3f 2f 1f 3f"
        names = ("in_pos", "in_normal", "in_uv", "in_layer", "in_tint")
        self._vaos = []
        self._buffers = []
        for mesh in [static, *moving]:
            if mesh.triangles == 0:
                self._vaos.append(None)
                continue
            buf = ctx.buffer(mesh.vertices.tobytes())
            self._buffers.append(buf)
            self._vaos.append(ctx.vertex_array(self.prog, [(buf, fmt, *names)]))
        self.n_moving = len(moving)
        self.prog["textures"].value = 0
        self.prog["light_pos"].value = tuple(float(x) for x in light_pos)
        self.prog["light_params"].value = (float(ambient), float(diffuse), float(falloff))
        self.prog["proj"].value = self._proj
        self.prog["zmap"].value = self._zmap
        self._closed = False

    def render(
        self, cam_to_world: np.ndarray, moving_poses: Sequence[np.ndarray] = ()
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres, 0 where empty) from the camera pose."""
        if self._closed:
            raise JlawError("this renderer was closed")
        T = np.asarray(cam_to_world, float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise JlawError(f"a camera pose must be a finite 4x4 matrix, got shape {T.shape}")
        if len(moving_poses) != self.n_moving:
            raise JlawError(f"{self.n_moving} moving meshes need as many poses, got {len(moving_poses)}")
        world_to_cam = np.eye(4)
        world_to_cam[:3, :3] = T[:3, :3].T
        world_to_cam[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        ctx = self.ctx
        self.fbo.use()
        self.fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        self.texture.use(location=0)
        # GLSL matrices are column-major: hand over the transpose's bytes
        self.prog["world_to_cam"].write(world_to_cam.T.astype("f4").tobytes())
        for k, vao in enumerate(self._vaos):
            if vao is None:
                continue
            M = np.eye(4) if k == 0 else np.asarray(moving_poses[k - 1], float)
            self.prog["model"].write(M.T.astype("f4").tobytes())
            vao.render()
        fbo = self.fbo
        if self._resolve is not None:
            ctx.disable(ctx.DEPTH_TEST)
            self._out_fbo.use()
            self.color.use(location=1)
            self.zbuf.use(location=2)
            self._resolve_vao.render(ctx.TRIANGLES, vertices=3)
            fbo = self._out_fbo
        W, H = self.width, self.height
        rgba = np.frombuffer(fbo.read(components=4, attachment=0), np.uint8).reshape(H, W, 4)
        z = np.frombuffer(fbo.read(components=1, attachment=1, dtype="f4"), np.float32).reshape(H, W)
        return rgba[:, :, :3].copy(), z.copy()

    def close(self) -> None:
        if self._closed:
            return
        extra = (
            []
            if self._resolve is None
            else [self._resolve_vao, self._resolve, self._out_fbo, self._out_color, self._out_z]
        )
        for obj in [
            *(v for v in self._vaos if v is not None),
            *self._buffers,
            *extra,
            self.fbo,
            self.color,
            self.zbuf,
            self.depth,
            self.texture,
            self.prog,
        ]:
            obj.release()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
