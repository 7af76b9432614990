"""Offscreen OpenGL renderer of `ObjectModel`s under OpenCV cameras (headless, through EGL).

One standalone EGL context serves the whole process (`get_renderer`): creating a context costs far
more than a render, and GPU buffers uploaded to it are reused by every later render of the same model.
Conventions are OpenCV's throughout: poses are 4x4 model-to-camera in mm, x right, y down, z forward,
row 0 is the top of the image and pixel (u, v) is centred on integer coordinates. Depth is z along the
optical axis in mm, written as a float into a colour attachment (exact to float precision, unlike a
depth buffer read back and inverted), 0 where nothing was drawn.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass

import moderngl
import numpy as np

from ..io.meshes import ObjectModel, PerModel

MAX_FBO_PIXELS = 1 << 23  # a batch is drawn into tiles of one framebuffer of at most this many pixels
MAX_FBO_SIZES = 8  # framebuffers kept, one per image size, the least recently used released first
NEAR_FRACTION = 1e-3  # near plane no closer than this fraction of the far plane (depth buffer precision)
SPHERE_MARGIN = 1.01  # bounding sphere grown by 1% so that rounding never clips the object
CULL_PROBE_SIZE = 64  # the probe renders that decide whether a model may be drawn without its back faces
CULL_PROBE_TOLERANCE = 0.005  # share of the silhouettes' pixels the culled probe renders may differ in (edge-on triangles)

VERTEX_SHADER = """
#version 330
uniform mat4 mv;    // model -> camera (OpenCV axes, mm)
uniform mat4 proj;  // camera -> clip, built from K with image rows going down (see opengl_projection)
uniform bool textured;
uniform vec3 light_dir;  // direction the light travels, camera frame, unit
uniform vec3 light_color;
uniform float ambient;
uniform float diffuse;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_color;  // lit vertex colour, or the light alone where the texture gives the colour
out vec2 v_uv;
out float v_z;
void main() {
    vec4 p = mv * vec4(in_pos, 1.0);
    vec3 n = normalize(mat3(mv) * in_normal);  // poses are rigid: no inverse transpose needed
    if (dot(n, p.xyz) > 0.0) n = -n;  // two-sided: BOP meshes are not consistently wound
    float shade = ambient + diffuse * max(dot(n, -light_dir), 0.0);
    v_color = (textured ? vec3(1.0) : in_color) * light_color * shade;
    v_uv = vec2(in_uv.x, 1.0 - in_uv.y);  // textures store their top row first, while uv has v up
    v_z = p.z;
    gl_Position = proj * p;
}
"""

FRAGMENT_SHADER = """
#version 330
uniform bool textured;
uniform sampler2D tex;
uniform float instance_id;  // 1-based index of the object in a scene, 0 = empty
in vec3 v_color;
in vec2 v_uv;
in float v_z;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec2 out_z_id;
void main() {
    out_color = vec4(textured ? texture(tex, v_uv).rgb * v_color : v_color, 1.0);
    out_z_id = vec2(v_z, instance_id);
}
"""


PHOTO_VERTEX_SHADER = """
#version 330
uniform mat4 mv;
uniform mat4 proj;
uniform mat4 light_proj;  // camera frame -> the shadow map's clip space
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
out vec4 v_shadow;
void main() {
    vec4 p = mv * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(mv) * in_normal;
    v_color = in_color;
    v_uv = vec2(in_uv.x, 1.0 - in_uv.y);
    v_shadow = light_proj * p;
    gl_Position = proj * p;
}
"""

# Per-fragment Blinn-Phong with the width of a GGX lobe of the material's roughness, energy-normalised;
# metals tint their highlight with the albedo and have no diffuse part. The first light casts shadows
# (a shadow map, 3 x 3 percentage-closer filtering).
PHOTO_FRAGMENT_SHADER = """
#version 330
const int MAX_LIGHTS = 3;
uniform bool textured;
uniform sampler2D tex;
uniform float instance_id;
uniform int n_lights;
uniform vec3 light_dirs[MAX_LIGHTS];    // where each light travels, camera frame, unit
uniform vec3 light_colors[MAX_LIGHTS];  // colour times intensity
uniform vec3 ambient;
uniform float roughness;
uniform float metalness;
uniform bool shadows;
uniform sampler2D shadow_map;
uniform float shadow_bias;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
in vec4 v_shadow;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec2 out_z_id;
float lit_fraction() {
    vec3 s = v_shadow.xyz / v_shadow.w * 0.5 + 0.5;
    if (s.x < 0.0 || s.x > 1.0 || s.y < 0.0 || s.y > 1.0) return 1.0;
    float z = min(s.z, 1.0) - shadow_bias;  // beyond the casters' range: still behind them
    vec2 texel = 1.0 / vec2(textureSize(shadow_map, 0));
    float sum = 0.0;
    for (int dx = -1; dx <= 1; ++dx)
        for (int dy = -1; dy <= 1; ++dy)
            sum += z > texture(shadow_map, s.xy + vec2(dx, dy) * texel).r ? 0.0 : 1.0;
    return sum / 9.0;
}
void main() {
    vec3 albedo = textured ? texture(tex, v_uv).rgb : v_color;
    vec3 n = normalize(v_normal);
    vec3 view = normalize(-v_pos);
    if (dot(n, view) < 0.0) n = -n;  // two-sided, as the plain shader
    float a = max(roughness * roughness, 0.02);
    float shininess = min(2.0 / (a * a) - 2.0, 4000.0);
    vec3 f0 = mix(vec3(0.04), albedo, metalness);
    vec3 color = ambient * albedo * (1.0 - 0.5 * metalness);
    for (int i = 0; i < n_lights; ++i) {
        vec3 l = -light_dirs[i];
        float lambert = max(dot(n, l), 0.0);
        if (lambert <= 0.0) continue;
        float visible = (i == 0 && shadows) ? lit_fraction() : 1.0;
        float highlight = pow(max(dot(n, normalize(l + view)), 0.0), shininess) * (shininess + 8.0) / 8.0;
        color += visible * lambert * light_colors[i] * (albedo * (1.0 - metalness) + f0 * highlight);
    }
    out_color = vec4(color, 1.0);
    out_z_id = vec2(v_pos.z, instance_id);
}
"""

SHADOW_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
void main() { gl_Position = mvp * vec4(in_pos, 1.0); }
"""

SHADOW_FRAGMENT_SHADER = """
#version 330
void main() {}
"""

SHADOW_MAP_SIZE = 1024
MAX_LIGHTS = 3


@dataclass(frozen=True)
class Lighting:
    """Photo-like light for `Renderer.render_scene`: one to MAX_LIGHTS directional lights (the first
    casts shadows where `shadows`), each with a colour times intensity, and a coloured ambient.
    Directions are where the light travels, in the camera frame."""

    directions: tuple[tuple[float, float, float], ...]
    colors: tuple[tuple[float, float, float], ...]
    ambient: tuple[float, float, float] = (0.3, 0.3, 0.3)
    shadows: bool = True


@dataclass(frozen=True)
class Material:
    """Surface response under `Lighting`: roughness in (0, 1] (small = sharp highlights), metalness in [0, 1]."""

    roughness: float = 0.6
    metalness: float = 0.0


@dataclass(frozen=True)
class Light:
    """Ambient + Lambert lighting; `direction` is where the light travels, in the camera frame."""

    direction: tuple[float, float, float] = (0.2, 0.3, 1.0)  # a headlight from slightly above left
    ambient: float = 0.5
    diffuse: float = 0.5
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class RenderOutput:
    """B renders (of one model, or one each: `render_each`); mask is depth > 0."""

    rgb: np.ndarray  # (B, H, W, 3) uint8
    depth: np.ndarray  # (B, H, W) float32, mm along the optical axis, 0 where empty
    mask: np.ndarray  # (B, H, W) bool


@dataclass
class SceneOutput:
    """Several models in one image, each pixel showing the nearest."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, mm, 0 where empty
    instance: np.ndarray  # (H, W) int16, index into the models list, -1 where empty


def opengl_projection(
    K: np.ndarray, width: int, height: int, near: np.ndarray, far: np.ndarray
) -> np.ndarray:
    """(B, 4, 4) OpenGL projections of OpenCV cameras K (B, 3, 3), acting on OpenCV camera coordinates.

    A point that K projects to (u, v) lands at window coordinates (u + 0.5, v + 0.5): OpenCV centres
    pixels on integers, OpenGL on half-integers. Window y is image v, so the framebuffer's first row
    (what glReadPixels returns first) is the top of the image and no flip is needed on read-back.
    """
    K = np.asarray(K, np.float64).reshape(-1, 3, 3)
    near, far = np.broadcast_to(near, len(K)), np.broadcast_to(far, len(K))
    P = np.zeros((len(K), 4, 4))
    P[:, 0, 0] = 2 * K[:, 0, 0] / width
    P[:, 0, 1] = 2 * K[:, 0, 1] / width
    P[:, 0, 2] = (2 * K[:, 0, 2] + 1) / width - 1
    P[:, 1, 1] = 2 * K[:, 1, 1] / height
    P[:, 1, 2] = (2 * K[:, 1, 2] + 1) / height - 1
    P[:, 2, 2] = (far + near) / (far - near)
    P[:, 2, 3] = -2 * far * near / (far - near)
    P[:, 3, 2] = 1
    return P


def locality_order(vertices: np.ndarray, faces: np.ndarray, bits: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(vertex order, renumbered faces) with vertices along a Morton curve and faces by first vertex.

    Mesh files often list faces in no spatial order; neighbouring triangles drawn together share
    shaded vertices and screen tiles, which makes a BOP model render about 1.5x faster on llvmpipe.
    """
    span = float(np.ptp(vertices, axis=0).max()) or 1.0
    cells = ((vertices - vertices.min(0)) / span * (2**bits - 1)).astype(np.int64)
    code = np.zeros(len(vertices), np.int64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    order = np.argsort(code, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new_faces = rank[faces]
    return order, new_faces[np.argsort(new_faces.min(1), kind="stable")]


@dataclass
class _GpuMesh:
    """A model's buffers on the GPU and its bounding sphere."""

    vaos: dict  # program's glo -> its VertexArray over the same buffers (one per shader program)
    buffers: tuple
    layout: list  # vertex_array content: [(vbo, format, *attribute names)]
    texture: moderngl.Texture | None
    center: np.ndarray  # (3,) mm, model frame
    radius: float
    cull: bool | None = None  # back faces may be skipped (closed, outward-wound); None: not probed yet

    def vao(self, ctx: moderngl.Context, program: moderngl.Program) -> moderngl.VertexArray:
        if program.glo not in self.vaos:  # attributes a program does not use are skipped
            self.vaos[program.glo] = ctx.vertex_array(program, self.layout, self.buffers[1], index_element_size=4,
                                                      skip_errors=True)
        return self.vaos[program.glo]

    def release(self) -> None:
        for obj in (*self.vaos.values(), *self.buffers, self.texture):
            if obj is not None:
                obj.release()


_egl_device: int | None = None  # the EGL device to open (device.resolve_device sets the CUDA device's)


def prefer_egl_device(index: int) -> None:
    """Open the renderer on EGL device `index` (a GPU's), if it is not made yet."""
    global _egl_device
    _egl_device = index


def _release_fbo(fbo: moderngl.Framebuffer) -> None:
    for attachment in (*fbo.color_attachments, fbo.depth_attachment):
        attachment.release()
    fbo.release()


def _create_context() -> moderngl.Context:
    """A headless OpenGL 3.3+ context through EGL; Mesa may need the surfaceless platform."""
    options = {} if _egl_device is None or "GLCONTEXT_DEVICE_INDEX" in os.environ else {"device_index": _egl_device}
    try:
        return moderngl.create_standalone_context(backend="egl", require=330, **options)
    except Exception as first:
        if os.environ.get("EGL_PLATFORM"):
            error = first
        else:
            os.environ["EGL_PLATFORM"] = "surfaceless"
            try:
                return moderngl.create_standalone_context(backend="egl", require=330, **options)
            except Exception as second:
                error = second
    raise RuntimeError(
        f"cannot create a headless OpenGL context through EGL ({error}). Install EGL and an OpenGL "
        "driver: on Debian/Ubuntu `apt-get install libegl1 libgl1-mesa-dri` (CPU, Mesa llvmpipe), "
        "or the NVIDIA driver with its EGL library (libnvidia-egl / libegl1 with glvnd) on a GPU machine."
    ) from None


class Renderer:
    """Renders models into reusable offscreen framebuffers; thread-safe (calls are serialised)."""

    def __init__(self) -> None:
        self.ctx = _create_context()
        self.gl_renderer = self.ctx.info["GL_RENDERER"]
        self.max_size = min(self.ctx.info["GL_MAX_TEXTURE_SIZE"], self.ctx.info["GL_MAX_RENDERBUFFER_SIZE"])
        self.program = self.ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        self._photo: tuple[moderngl.Program, moderngl.Program, moderngl.Framebuffer] | None = None  # made on first use
        self.n_uploads = 0  # meshes uploaded so far: tests check that a model is uploaded once
        self._meshes = PerModel(self._upload, release=_GpuMesh.release)
        self._fbos: dict[tuple[int, int], tuple[moderngl.Framebuffer, int]] = {}
        self._lock = threading.Lock()
        self.ctx.disable(moderngl.CULL_FACE)
        self.ctx.enable(moderngl.DEPTH_TEST)

    # -- resources -------------------------------------------------------------------------------

    def _upload(self, model: ObjectModel) -> _GpuMesh:
        """The model's GPU buffers (`_meshes` makes them on first use and frees those of dead models)."""
        attributes = [model.vertices, model.normals, model.colors]
        names = ["in_pos", "in_normal", "in_color"]
        texture = None
        if model.is_textured:
            attributes.append(model.uv)
            names.append("in_uv")
            image = np.ascontiguousarray(model.texture, np.uint8)
            texture = self.ctx.texture((image.shape[1], image.shape[0]), 3, image.tobytes(), alignment=1)
            texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            texture.build_mipmaps()
        order, faces = locality_order(model.vertices, model.faces)
        data = np.hstack([np.asarray(a, np.float32)[order] for a in attributes])
        vbo = self.ctx.buffer(data.tobytes())
        ibo = self.ctx.buffer(faces.astype(np.int32).tobytes())
        layout = " ".join(f"{a.shape[1]}f" for a in attributes)
        lo, hi = model.vertices.min(0), model.vertices.max(0)
        center = (lo + hi) / 2.0
        radius = float(np.linalg.norm(model.vertices - center, axis=1).max())
        self.n_uploads += 1
        return _GpuMesh({}, (vbo, ibo), [(vbo, layout, *names)], texture, center.astype(np.float64), radius)

    def _fbo(self, width: int, height: int, tiles: int) -> moderngl.Framebuffer:
        """A framebuffer of at least `tiles` images of width x height stacked vertically, reused per size.

        Attachments: RGBA8 colour, RG32F (z in mm, 1-based instance id), and a depth buffer for the
        depth test only. It grows by doubling, up to `_tiles_per_fbo`. The MAX_FBO_SIZES sizes used
        last are kept: training samples render windows of ever other sizes.
        """
        fbo, capacity = self._fbos.pop((width, height), (None, 0))
        if capacity < tiles:
            if fbo is not None:
                _release_fbo(fbo)
            capacity = min(max(tiles, 2 * capacity), self._tiles_per_fbo(width, height))
            size = (width, height * capacity)
            fbo = self.ctx.framebuffer(
                [self.ctx.renderbuffer(size, 4), self.ctx.renderbuffer(size, 2, dtype="f4")],
                self.ctx.depth_renderbuffer(size),
            )
        self._fbos[(width, height)] = (fbo, capacity)  # last used: at the end (dicts keep their order)
        while len(self._fbos) > MAX_FBO_SIZES:
            _release_fbo(self._fbos.pop(next(iter(self._fbos)))[0])
        return fbo

    def _tiles_per_fbo(self, width: int, height: int) -> int:
        """How many images of this size one framebuffer holds (the GL size limit, MAX_FBO_PIXELS)."""
        if not (0 < width <= self.max_size and 0 < height <= self.max_size):
            raise ValueError(f"image size {width}x{height} out of range 1..{self.max_size}")
        return max(1, min(self.max_size // height, MAX_FBO_PIXELS // (width * height)))

    # -- drawing ---------------------------------------------------------------------------------

    def _set_light(self, light: Light | None) -> None:
        light = light or Light()
        direction = np.asarray(light.direction, np.float64)
        self.program["light_dir"].value = tuple(direction / np.linalg.norm(direction))
        self.program["light_color"].value = tuple(float(c) for c in light.color)
        self.program["ambient"].value = float(light.ambient)
        self.program["diffuse"].value = float(light.diffuse)

    def _draw(self, gpu: _GpuMesh, pose: np.ndarray, proj: np.ndarray, instance_id: int = 1,
              program: moderngl.Program | None = None) -> None:
        program = program or self.program
        program["mv"].write(np.ascontiguousarray(pose.T, np.float32))
        program["proj"].write(np.ascontiguousarray(proj.T, np.float32))
        program["instance_id"].value = float(instance_id)
        program["textured"].value = gpu.texture is not None
        if gpu.texture is not None:
            gpu.texture.use(0)
            program["tex"].value = 0
        gpu.vao(self.ctx, program).render(moderngl.TRIANGLES)

    def _photo_programs(self) -> tuple[moderngl.Program, moderngl.Program, moderngl.Framebuffer]:
        """(lit program, shadow-depth program, shadow framebuffer), made on first use."""
        if self._photo is None:
            lit = self.ctx.program(vertex_shader=PHOTO_VERTEX_SHADER, fragment_shader=PHOTO_FRAGMENT_SHADER)
            depth = self.ctx.program(vertex_shader=SHADOW_VERTEX_SHADER, fragment_shader=SHADOW_FRAGMENT_SHADER)
            shadow_map = self.ctx.depth_texture((SHADOW_MAP_SIZE, SHADOW_MAP_SIZE))
            shadow_map.compare_func = ""  # read raw depths; the shader compares them itself
            shadow_map.filter = (moderngl.NEAREST, moderngl.NEAREST)
            shadow_map.repeat_x = shadow_map.repeat_y = False
            self._photo = (lit, depth, self.ctx.framebuffer(depth_attachment=shadow_map))
        return self._photo

    def _shadow_pass(self, gpus, poses: np.ndarray, casters: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, float]:
        """Draw the casters' depth as seen along `direction` (camera frame) into the shadow map;
        returns the (4, 4) camera-frame -> shadow clip transform and the depth bias (a few mm, in
        the map's units). An orthographic light fitted around the casters' bounding spheres: a
        directional light's shadows."""
        _, depth_program, fbo = self._photo_programs()
        d = direction / np.linalg.norm(direction)
        helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(d, helper)
        u /= np.linalg.norm(u)
        basis = np.stack([u, np.cross(d, u), d])
        centers = np.array([basis @ (p[:3, :3] @ g.center + p[:3, 3]) for g, p in zip(gpus, poses)])[casters]
        radii = np.array([SPHERE_MARGIN * g.radius for g in gpus])[casters]
        lo, hi = (centers - radii[:, None]).min(0), (centers + radii[:, None]).max(0)
        half = max(float((hi[:2] - lo[:2]).max()) / 2, 1e-3)
        mid = (lo + hi) / 2
        depth_span = max(float(hi[2] - lo[2]), 1e-3)
        scale = np.diag([1 / half, 1 / half, 2 / depth_span, 1.0])
        shift = np.eye(4)
        shift[:3, 3] = [-mid[0], -mid[1], -lo[2] - depth_span / 2]
        rotate = np.eye(4)
        rotate[:3, :3] = basis
        light_proj = scale @ shift @ rotate
        fbo.use()
        fbo.clear(depth=1.0)
        self.ctx.viewport = (0, 0, SHADOW_MAP_SIZE, SHADOW_MAP_SIZE)
        for index in np.flatnonzero(casters):
            depth_program["mvp"].write(np.ascontiguousarray((light_proj @ poses[index]).T, np.float32))
            gpus[index].vao(self.ctx, depth_program).render(moderngl.TRIANGLES)
        return light_proj, 2.0 * max(2.0, 0.004 * depth_span) / depth_span

    def _set_lighting(self, program: moderngl.Program, lighting: Lighting, light_proj: np.ndarray | None,
                      shadow_bias: float = 0.0) -> None:
        n = min(len(lighting.directions), MAX_LIGHTS)
        if n < 1 or len(lighting.colors) < n:
            raise ValueError("Lighting needs one to three directions, each with a colour")
        directions = [np.asarray(d, np.float64) / np.linalg.norm(d) for d in lighting.directions[:n]]
        pad = [(0.0, 0.0, 1.0)] * (MAX_LIGHTS - n)
        program["n_lights"].value = n
        program["light_dirs"].value = [tuple(float(v) for v in d) for d in directions] + pad
        program["light_colors"].value = [tuple(float(v) for v in c) for c in lighting.colors[:n]] + pad
        program["ambient"].value = tuple(float(v) for v in lighting.ambient)
        program["shadows"].value = light_proj is not None
        program["light_proj"].write(np.ascontiguousarray((light_proj if light_proj is not None else np.eye(4)).T, np.float32))
        if light_proj is not None:
            self._photo_programs()[2].depth_attachment.use(1)
            program["shadow_map"].value = 1
            program["shadow_bias"].value = float(shadow_bias)

    @staticmethod
    def _depth_range(gpu: _GpuMesh, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(near, far) per pose from the bounding sphere; far <= 0 (or NaN) means nothing is in front."""
        z_center = poses[:, 2, :3] @ gpu.center + poses[:, 2, 3]
        radius = SPHERE_MARGIN * gpu.radius + 1e-3
        far = z_center + radius
        return np.maximum(z_center - radius, NEAR_FRACTION * far), far

    def render(
        self,
        model: ObjectModel,
        poses: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        light: Light | None = None,
    ) -> RenderOutput:
        """Render `model` under poses (4,4)|(B,4,4) with K (3,3)|(B,3,3); always returns a batch of B."""
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        Ks = np.asarray(K, np.float64).reshape(-1, 3, 3)
        if len(Ks) not in (1, len(poses)) and len(poses) != 1:
            raise ValueError(f"{len(poses)} poses but {len(Ks)} camera matrices")
        n = max(len(poses), len(Ks))
        poses, Ks = np.broadcast_to(poses, (n, 4, 4)), np.broadcast_to(Ks, (n, 3, 3))
        with self._lock, self.ctx:
            gpu = self._meshes(model)
            if gpu.cull is None:
                gpu.cull = self._culls_alike(gpu)
            self._set_light(light)
            rgb, depth = self._draw_batch(gpu, poses, Ks, width, height, gpu.cull)
        return RenderOutput(rgb, depth, depth > 0)

    def _draw_batch(self, gpu: _GpuMesh, poses: np.ndarray, Ks: np.ndarray, width: int, height: int,
                    cull: bool) -> tuple[np.ndarray, np.ndarray]:
        """(rgb, depth) of one model under each pose and K (the context held, the light set)."""
        n = len(poses)
        rgb = np.empty((n, height, width, 3), np.uint8)
        depth = np.empty((n, height, width), np.float32)
        tiles = self._tiles_per_fbo(width, height)
        near, far = self._depth_range(gpu, poses)
        visible = far > 0
        projs = opengl_projection(Ks, width, height, near, np.where(visible, far, 1.0))
        # a camera inside the model's bounding sphere may look at a closed mesh from within
        outside = np.linalg.norm(poses[:, :3, :3] @ gpu.center + poses[:, :3, 3], axis=1) > SPHERE_MARGIN * gpu.radius
        self.ctx.cull_face = "front"  # the image's y runs down, which mirrors the winding: an outward face turns clockwise
        try:
            for start in range(0, n, tiles):
                stop = min(start + tiles, n)
                fbo = self._fbo(width, height, stop - start)
                fbo.use()
                viewport = (0, 0, width, height * (stop - start))
                fbo.clear(viewport=viewport)
                for i in range(start, stop):
                    if visible[i]:
                        (self.ctx.enable if cull and outside[i] else self.ctx.disable)(moderngl.CULL_FACE)
                        self.ctx.viewport = (0, height * (i - start), width, height)
                        self._draw(gpu, poses[i], projs[i])
                fbo.read_into(rgb[start:stop], viewport, components=3, attachment=0, alignment=1)
                fbo.read_into(depth[start:stop], viewport, components=1, attachment=1, dtype="f4")
        finally:
            self.ctx.disable(moderngl.CULL_FACE)
            self.ctx.cull_face = "back"  # OpenGL's default, for whatever draws next
        return rgb, depth

    def _culls_alike(self, gpu: _GpuMesh) -> bool:
        """Whether the model looks the same without its back faces, from 14 directions around it: true
        for a closed, outward-wound mesh, and a third to two fifths faster to draw on a CPU. An open
        mesh, one wound inside out or one with single-sided parts shows a back face from some side."""
        directions = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                              + [[x, y, 1] for x in (-1, 1) for y in (-1, 1)] + [[x, y, -1] for x in (-1, 1) for y in (-1, 1)], float)
        poses = []
        for d in directions / np.linalg.norm(directions, axis=1, keepdims=True):
            up = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
            x = np.cross(up, d)
            x /= np.linalg.norm(x)
            pose = np.eye(4)
            pose[:3, :3] = np.stack([x, np.cross(d, x), d])
            pose[:3, 3] = [0.0, 0.0, 3.0 * gpu.radius] - pose[:3, :3] @ gpu.center
            poses.append(pose)
        size = CULL_PROBE_SIZE
        K = np.array([[1.2 * size, 0.0, (size - 1) / 2], [0.0, 1.2 * size, (size - 1) / 2], [0.0, 0.0, 1.0]])
        poses, Ks = np.stack(poses), np.broadcast_to(K, (len(poses), 3, 3))
        self._set_light(None)
        rgb, depth = self._draw_batch(gpu, poses, Ks, size, size, cull=False)
        culled_rgb, culled_depth = self._draw_batch(gpu, poses, Ks, size, size, cull=True)
        differ = (rgb != culled_rgb).any(-1) | ((depth > 0) != (culled_depth > 0))
        return bool(differ.sum() <= CULL_PROBE_TOLERANCE * max((depth > 0).sum(), 1))

    def render_each(self, models: list[ObjectModel], poses: np.ndarray, Ks: np.ndarray, size: int) -> RenderOutput:
        """Each model at its own pose (B, 4, 4) and K (B, 3, 3), S x S: several objects or hypotheses of
        one image, one `render` call per distinct model."""
        out = RenderOutput(np.zeros((len(models), size, size, 3), np.uint8), np.zeros((len(models), size, size), np.float32),
                           np.zeros((len(models), size, size), bool))
        groups: dict[int, list[int]] = {}
        for i, model in enumerate(models):
            groups.setdefault(id(model), []).append(i)
        for members in groups.values():
            part = self.render(models[members[0]], poses[members], Ks[members], size, size)
            out.rgb[members], out.depth[members], out.mask[members] = part.rgb, part.depth, part.mask
        return out

    def render_scene(
        self,
        models: list[ObjectModel],
        poses: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        light: Light | None = None,
        background: np.ndarray | None = None,
        lighting: Lighting | None = None,
        materials: list[Material] | None = None,
        casters: np.ndarray | None = None,
    ) -> SceneOutput:
        """Render several objects (one pose each) into one image, z-buffered against each other.

        All objects share one near/far range so that the depth test compares them correctly.
        `background` (H, W, 3) uint8, if given, shows where no object is. With `lighting` (and a
        `materials` entry per model) the image is shaded like a photo instead of by `light`:
        highlights, several coloured lights, and shadows cast by the models that `casters` (bool per
        model, default all) marks; a support plane should not be a caster.
        """
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        if len(poses) != len(models):
            raise ValueError(f"{len(models)} models but {len(poses)} poses")
        self._tiles_per_fbo(width, height)
        rgb = np.empty((height, width, 3), np.uint8)
        z_id = np.empty((height, width, 2), np.float32)
        with self._lock, self.ctx:
            gpus = [self._meshes(m) for m in models]
            ranges = np.array([self._depth_range(g, p[None]) for g, p in zip(gpus, poses)]).reshape(-1, 2)
            visible = ranges[:, 1] > 0
            fbo = self._fbo(width, height, 1)
            fbo.use()
            viewport = (0, 0, width, height)
            fbo.clear(viewport=viewport)
            if visible.any():
                far = ranges[visible, 1].max()
                near = max(ranges[visible, 0].min(), NEAR_FRACTION * far)
                proj = opengl_projection(K, width, height, near, far)[0]
                program = self.program
                if lighting is None:
                    self._set_light(light)
                else:
                    program = self._photo_programs()[0]
                    casters = np.ones(len(models), bool) if casters is None else np.asarray(casters, bool)
                    light_proj, bias = None, 0.0
                    if lighting.shadows and casters.any():
                        light_proj, bias = self._shadow_pass(gpus, poses, casters, np.asarray(lighting.directions[0], np.float64))
                        fbo.use()
                    self._set_lighting(program, lighting, light_proj, bias)
                self.ctx.viewport = viewport
                for index in np.flatnonzero(visible):
                    if lighting is not None:
                        material = materials[index] if materials is not None else Material()
                        program["roughness"].value = float(material.roughness)
                        program["metalness"].value = float(material.metalness)
                    self._draw(gpus[index], poses[index], proj, int(index) + 1, program)
            fbo.read_into(rgb, viewport, components=3, attachment=0, alignment=1)
            fbo.read_into(z_id, viewport, components=2, attachment=1, dtype="f4")
        instance = z_id[..., 1].astype(np.int16) - 1
        if background is not None:
            rgb = np.where((instance >= 0)[..., None], rgb, np.asarray(background, np.uint8))
        return SceneOutput(rgb, np.ascontiguousarray(z_id[..., 0]), instance)


_renderer: Renderer | None = None
_renderer_pid: int | None = None
_renderer_lock = threading.Lock()


def get_renderer() -> Renderer:
    """The process-wide renderer, created on first use.

    An OpenGL context does not survive fork (Mesa's worker threads are gone in the child, which then
    hangs), so a child forked after the renderer was made gets a clear error instead.
    """
    global _renderer, _renderer_pid
    with _renderer_lock:
        if _renderer is None:
            _renderer, _renderer_pid = Renderer(), os.getpid()
        elif _renderer_pid != os.getpid():
            raise RuntimeError(
                "the renderer was created before this process was forked, and OpenGL contexts do not "
                "survive fork: create it only in the worker processes, or start them with 'spawn'"
            )
        return _renderer
