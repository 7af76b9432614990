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
import weakref
from dataclasses import dataclass

import moderngl
import numpy as np

from ..io.meshes import ObjectModel

MAX_FBO_PIXELS = 1 << 23  # a batch is drawn into tiles of one framebuffer of at most this many pixels
NEAR_FRACTION = 1e-3  # near plane no closer than this fraction of the far plane (depth buffer precision)
SPHERE_MARGIN = 1.01  # bounding sphere grown by 1% so that rounding never clips the object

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


@dataclass(frozen=True)
class Light:
    """Ambient + Lambert lighting; `direction` is where the light travels, in the camera frame."""

    direction: tuple[float, float, float] = (0.2, 0.3, 1.0)  # a headlight from slightly above left
    ambient: float = 0.5
    diffuse: float = 0.5
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class RenderOutput:
    """One model under B poses; mask is depth > 0."""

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
    """A model's buffers on the GPU and its bounding sphere, tied to the model by a weak reference."""

    model: weakref.ref
    vao: moderngl.VertexArray
    buffers: tuple
    texture: moderngl.Texture | None
    center: np.ndarray  # (3,) mm, model frame
    radius: float

    def release(self) -> None:
        for obj in (self.vao, *self.buffers, self.texture):
            if obj is not None:
                obj.release()


def _create_context() -> moderngl.Context:
    """A headless OpenGL 3.3+ context through EGL; Mesa may need the surfaceless platform."""
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as first:
        if os.environ.get("EGL_PLATFORM"):
            error = first
        else:
            os.environ["EGL_PLATFORM"] = "surfaceless"
            try:
                return moderngl.create_standalone_context(backend="egl", require=330)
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
        self.n_uploads = 0  # meshes uploaded so far: tests check that a model is uploaded once
        self._meshes: dict[int, _GpuMesh] = {}
        self._fbos: dict[tuple[int, int], tuple[moderngl.Framebuffer, int]] = {}
        self._lock = threading.Lock()
        self.ctx.disable(moderngl.CULL_FACE)
        self.ctx.enable(moderngl.DEPTH_TEST)

    # -- resources -------------------------------------------------------------------------------

    def _mesh(self, model: ObjectModel) -> _GpuMesh:
        """The model's GPU buffers, uploaded on first use; entries of dead models are freed here."""
        gpu = self._meshes.get(id(model))
        if gpu is not None and gpu.model() is model:
            return gpu
        for key in [k for k, g in self._meshes.items() if g.model() is None]:
            self._meshes.pop(key).release()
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
        vao = self.ctx.vertex_array(self.program, [(vbo, layout, *names)], ibo, index_element_size=4)
        lo, hi = model.vertices.min(0), model.vertices.max(0)
        center = (lo + hi) / 2.0
        radius = float(np.linalg.norm(model.vertices - center, axis=1).max())
        gpu = _GpuMesh(weakref.ref(model), vao, (vbo, ibo), texture, center.astype(np.float64), radius)
        self._meshes[id(model)] = gpu
        self.n_uploads += 1
        return gpu

    def _fbo(self, width: int, height: int, tiles: int) -> moderngl.Framebuffer:
        """A framebuffer of at least `tiles` images of width x height stacked vertically, reused per size.

        Attachments: RGBA8 colour, RG32F (z in mm, 1-based instance id), and a depth buffer for the
        depth test only. It grows by doubling, up to `_tiles_per_fbo`.
        """
        fbo, capacity = self._fbos.get((width, height), (None, 0))
        if capacity < tiles:
            if fbo is not None:
                for attachment in (*fbo.color_attachments, fbo.depth_attachment):
                    attachment.release()
                fbo.release()
            capacity = min(max(tiles, 2 * capacity), self._tiles_per_fbo(width, height))
            size = (width, height * capacity)
            fbo = self.ctx.framebuffer(
                [self.ctx.renderbuffer(size, 4), self.ctx.renderbuffer(size, 2, dtype="f4")],
                self.ctx.depth_renderbuffer(size),
            )
            self._fbos[(width, height)] = (fbo, capacity)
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

    def _draw(self, gpu: _GpuMesh, pose: np.ndarray, proj: np.ndarray, instance_id: int = 1) -> None:
        self.program["mv"].write(np.ascontiguousarray(pose.T, np.float32))
        self.program["proj"].write(np.ascontiguousarray(proj.T, np.float32))
        self.program["instance_id"].value = float(instance_id)
        self.program["textured"].value = gpu.texture is not None
        if gpu.texture is not None:
            gpu.texture.use(0)
            self.program["tex"].value = 0
        gpu.vao.render(moderngl.TRIANGLES)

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
        rgb = np.empty((n, height, width, 3), np.uint8)
        depth = np.empty((n, height, width), np.float32)
        tiles = self._tiles_per_fbo(width, height)
        with self._lock, self.ctx:
            gpu = self._mesh(model)
            near, far = self._depth_range(gpu, poses)
            visible = far > 0
            projs = opengl_projection(Ks, width, height, near, np.where(visible, far, 1.0))
            self._set_light(light)
            for start in range(0, n, tiles):
                stop = min(start + tiles, n)
                fbo = self._fbo(width, height, stop - start)
                fbo.use()
                viewport = (0, 0, width, height * (stop - start))
                fbo.clear(viewport=viewport)
                for i in range(start, stop):
                    if visible[i]:
                        self.ctx.viewport = (0, height * (i - start), width, height)
                        self._draw(gpu, poses[i], projs[i])
                fbo.read_into(rgb[start:stop], viewport, components=3, attachment=0, alignment=1)
                fbo.read_into(depth[start:stop], viewport, components=1, attachment=1, dtype="f4")
        return RenderOutput(rgb, depth, depth > 0)

    def render_scene(
        self,
        models: list[ObjectModel],
        poses: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        light: Light | None = None,
        background: np.ndarray | None = None,
    ) -> SceneOutput:
        """Render several objects (one pose each) into one image, z-buffered against each other.

        All objects share one near/far range so that the depth test compares them correctly.
        `background` (H, W, 3) uint8, if given, shows where no object is.
        """
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        if len(poses) != len(models):
            raise ValueError(f"{len(models)} models but {len(poses)} poses")
        self._tiles_per_fbo(width, height)
        rgb = np.empty((height, width, 3), np.uint8)
        z_id = np.empty((height, width, 2), np.float32)
        with self._lock, self.ctx:
            gpus = [self._mesh(m) for m in models]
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
                self._set_light(light)
                self.ctx.viewport = viewport
                for index in np.flatnonzero(visible):
                    self._draw(gpus[index], poses[index], proj, int(index) + 1)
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
