"""The preview renderer: the procedural head drawn with moderngl.

Call order::

    with FaceRenderer((320, 320)) as renderer:          # EGL, no display needed
        frame = renderer.render(values, channels)        # (H, W, 3) uint8
        for frame in renderer.render_sequence(weights, channels): ...

The renderer blends the morph targets of :func:`~dam_live.preview.mesh.build_face_mesh`
in the vertex shader (deltas in a float texture indexed by ``gl_VertexID``,
weights in a uniform array), lights it per fragment and resolves a 4x MSAA
renderbuffer. It never reads a clock: the caller picks which frame of
weights to draw, so the picture follows the same times as the evaluator.

Shaders are the files in the top-level ``shaders/`` folder (the package
``dam_live.shaders`` once installed); see :func:`shader_source`.
"""

from __future__ import annotations

import importlib.resources
import logging
import math
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from ..errors import RenderError
from .mesh import MORPH_CHANNELS, FaceMesh, build_face_mesh, morph_index, weights_to_morph_vector
from .overlay import DEFAULT_OVERLAY_CHANNELS, draw_channel_bars, draw_label, pick_overlay_channels

__all__ = [
    "FaceRenderer",
    "create_headless_context",
    "load_program",
    "render_side_by_side",
    "shader_source",
    "split_program",
]

logger = logging.getLogger(__name__)

_REPO_SHADERS = Path(__file__).resolve().parents[2] / "shaders"
_MORPH_TEXTURE_WIDTH = 4096
_MAX_ACTIVE = 64  # = MAX_ACTIVE in face.glsl
_FRAMINGS = {
    # name: (look-at point, visible height in head units)
    "head": (np.array([0.0, -0.22, 0.0]), 3.0),
    "face": (np.array([0.0, -0.15, 0.0]), 2.25),
    "mouth": (None, 1.0),
}

_PALETTE = {
    "u_skin": (0.96, 0.78, 0.66),
    "u_lip": (0.80, 0.38, 0.40),
    "u_cavity": (0.22, 0.05, 0.07),
    "u_teeth": (0.97, 0.96, 0.90),
    "u_tongue": (0.86, 0.45, 0.48),
    "u_iris": (0.30, 0.52, 0.72),
    "u_hair": (0.36, 0.22, 0.14),
    "u_shirt": (0.25, 0.45, 0.62),
}
_BACKGROUND = ((0.44, 0.52, 0.62), (0.18, 0.21, 0.27))  # top, bottom (sRGB)


# --- shaders ------------------------------------------------------------------------


def shader_source(name: str) -> str:
    """Text of the GLSL program file *name* (e.g. ``"face.glsl"``).

    Looked up in the installed package ``dam_live.shaders`` first, then in the
    ``shaders/`` folder of a source checkout.

    Raises
    ------
    RenderError
        If the file is in neither place.
    """
    try:
        resource = importlib.resources.files("dam_live.shaders").joinpath(name)
        if resource.is_file():
            return resource.read_text(encoding="utf-8")
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError):
        pass
    path = _REPO_SHADERS / name
    if path.is_file():
        return path.read_text(encoding="utf-8")
    raise RenderError(f"shader {name!r} not found in the package dam_live.shaders nor in {_REPO_SHADERS}")


def split_program(source: str) -> tuple[str, str]:
    """Vertex and fragment sources of a single-file program.

    The file starts with ``#version`` and has ``#if defined VERTEX_SHADER``
    / ``#elif defined FRAGMENT_SHADER`` sections (moderngl-window style);
    the matching ``#define`` goes right after the ``#version`` line.
    """
    first, _, rest = source.partition("\n")
    if not first.strip().startswith("#version"):
        raise RenderError("a shader program must start with a #version line")
    if "VERTEX_SHADER" not in rest or "FRAGMENT_SHADER" not in rest:
        raise RenderError("a shader program needs VERTEX_SHADER and FRAGMENT_SHADER sections")
    return (
        f"{first}\n#define VERTEX_SHADER 1\n{rest}",
        f"{first}\n#define FRAGMENT_SHADER 1\n{rest}",
    )


def load_program(ctx, name: str):
    """Compile and link the program file *name* in *ctx*."""
    vertex, fragment = split_program(shader_source(name))
    try:
        return ctx.program(vertex_shader=vertex, fragment_shader=fragment)
    except Exception as error:  # moderngl raises a bare Error with the GL log
        raise RenderError(f"shader {name!r} failed to build: {error}") from None


def create_headless_context(*, require: int = 330):
    """A standalone OpenGL context through EGL (no display needed).

    Raises
    ------
    RenderError
        If moderngl is missing or EGL cannot give a context.
    """
    try:
        import moderngl
    except ImportError as error:
        raise RenderError(f"the preview needs moderngl ({error}); pip install moderngl") from None
    try:
        return moderngl.create_standalone_context(require=require, backend="egl")
    except Exception as error:
        raise RenderError(
            f"could not create a headless OpenGL {require // 100}.{require // 10 % 10} context "
            f"through EGL ({error}); install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
        ) from None


# --- camera -------------------------------------------------------------------------


def _perspective(fovy: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(fovy / 2.0)
    return np.array(
        [
            [f / aspect, 0.0, 0.0, 0.0],
            [0.0, f, 0.0, 0.0],
            [0.0, 0.0, (far + near) / (near - far), 2.0 * far * near / (near - far)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def _look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    side = np.cross(forward, up)
    side = side / np.linalg.norm(side)
    true_up = np.cross(side, forward)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = side, true_up, -forward
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _rotation(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    ry = np.array([[cy, 0, sy, 0], [0, 1, 0, 0], [-sy, 0, cy, 0], [0, 0, 0, 1.0]])
    rx = np.array([[1, 0, 0, 0], [0, cp, -sp, 0], [0, sp, cp, 0], [0, 0, 0, 1.0]])
    return rx @ ry


def _gl(matrix: np.ndarray) -> bytes:
    """Row-major NumPy matrix -> column-major float32 bytes for a mat4 uniform."""
    return np.ascontiguousarray(matrix.T, dtype=np.float32).tobytes()


# --- the renderer ---------------------------------------------------------------------


class FaceRenderer:
    """Draws the head for one frame of blend-shape weights.

    Parameters
    ----------
    size : (int, int)
        Frame width and height in pixels.
    ctx : moderngl.Context, optional
        A context to draw with (a window's); default: a new headless EGL
        context, owned and released by this renderer.
    samples : int
        MSAA samples (default 4; clipped to what the driver offers, 0 = none).
    supersample : int
        Render at this many times the size and average down (default 1).
        ``samples=0, supersample=2`` antialiases shading too and is faster
        than 4x MSAA on Mesa's software rasteriser (llvmpipe).
    framing : {"head", "face", "mouth"}
        How close the camera is (default ``"head"``: head and neck).
    yaw, pitch : float
        Head turn in degrees (default 12 and 0: a little to the side, so the
        lips and the open jaw read in depth; positive pitch nods down).
    overlay_channels : sequence of str
        Channels the bar overlay shows, when present
        (default :data:`~dam_live.preview.overlay.DEFAULT_OVERLAY_CHANNELS`).

    Raises
    ------
    RenderError
        If no GL context can be had or a shader does not build.
    """

    def __init__(
        self,
        size: tuple[int, int] = (512, 512),
        *,
        ctx=None,
        samples: int = 4,
        supersample: int = 1,
        framing: str = "head",
        yaw: float = 12.0,
        pitch: float = 0.0,
        overlay_channels: Sequence[str] = DEFAULT_OVERLAY_CHANNELS,
    ) -> None:
        width, height = (int(size[0]), int(size[1]))
        if not (8 <= width <= 8192 and 8 <= height <= 8192):
            raise RenderError(f"frame size must be between 8x8 and 8192x8192, got {width}x{height}")
        if framing not in _FRAMINGS:
            raise RenderError(f"framing must be one of {sorted(_FRAMINGS)}, got {framing!r}")
        if not 1 <= int(supersample) <= 4:
            raise RenderError(f"supersample must be 1 to 4, got {supersample!r}")
        self.size = (width, height)
        self.supersample = int(supersample)
        self._internal = (width * self.supersample, height * self.supersample)
        self.overlay_channels = tuple(overlay_channels)
        self.dropped_values = 0  # non-finite weights replaced by 0
        self._own_ctx = ctx is None
        self.ctx = create_headless_context() if ctx is None else ctx
        self._activate()
        self.mesh: FaceMesh = build_face_mesh()
        self._index_cache: dict[tuple, dict[int, int]] = {}
        try:
            self._build_gl(samples)
        except RenderError:
            self.release()
            raise
        except Exception as error:
            self.release()
            raise RenderError(f"could not set up the preview renderer: {error}") from None
        self._set_camera(framing, math.radians(yaw), math.radians(pitch))

    # -- setup --

    def _build_gl(self, samples: int) -> None:
        import moderngl

        ctx, mesh = self.ctx, self.mesh
        self._resources = []
        keep = self._resources.append
        self.program = load_program(ctx, "face.glsl")
        self.overlay_program = load_program(ctx, "overlay.glsl")
        self.background_program = load_program(ctx, "background.glsl")
        keep(self.program), keep(self.overlay_program), keep(self.background_program)

        vertices = np.concatenate(
            [mesh.positions, mesh.normals, mesh.material[:, None], mesh.params], axis=1
        ).astype("f4")
        vbo = ctx.buffer(vertices.tobytes())
        ibo = ctx.buffer(mesh.indices.astype("u4").tobytes())
        keep(vbo), keep(ibo)
        self.vao = ctx.vertex_array(
            self.program,
            [(vbo, "3f 3f 1f 2f", "in_position", "in_normal", "in_material", "in_param")],
            index_buffer=ibo,
            index_element_size=4,
        )
        keep(self.vao)

        # morph deltas: (K, 2, V, 3) -> texels (2k + kind) * V + v, RGBA32F
        deltas = np.stack([mesh.morph_positions, mesh.morph_normals], axis=1).reshape(-1, 3)
        texels = np.zeros((len(deltas), 4), dtype="f4")
        texels[:, :3] = deltas
        rows = -(-len(texels) // _MORPH_TEXTURE_WIDTH)
        padded = np.zeros((rows * _MORPH_TEXTURE_WIDTH, 4), dtype="f4")
        padded[: len(texels)] = texels
        self.morph_texture = ctx.texture((_MORPH_TEXTURE_WIDTH, rows), 4, padded.tobytes(), dtype="f4")
        self.morph_texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        keep(self.morph_texture)
        self.program["u_morphs"].value = 0
        self.program["u_vertex_count"].value = mesh.vertex_count
        self.program["u_morph_vertex_count"].value = mesh.morph_vertex_count
        for name, color in _PALETTE.items():
            self.program[name].value = color
        self.background_program["u_top"].value = _BACKGROUND[0]
        self.background_program["u_bottom"].value = _BACKGROUND[1]
        self.background_vao = ctx.vertex_array(self.background_program, [])
        keep(self.background_vao)

        max_samples = int(getattr(ctx, "max_samples", 0) or 0)
        self.samples = max(0, min(int(samples), max_samples))
        if self.samples < samples:
            logger.info("MSAA: %d samples asked, the driver offers %d", samples, max_samples)
        self.msaa_fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(self._internal, 4, samples=self.samples)],
            depth_attachment=ctx.depth_renderbuffer(self._internal, samples=self.samples),
        )
        self.resolve_fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer(self._internal, 4)])
        for fbo in (self.msaa_fbo, self.resolve_fbo):
            keep(fbo)
            keep(fbo.color_attachments[0])
        keep(self.msaa_fbo.depth_attachment)

        quad = np.array(
            [[-1, -1, 0, 1], [1, -1, 1, 1], [-1, 1, 0, 0], [1, 1, 1, 0]], dtype="f4"
        )  # uv y flipped: images are stored top row first
        self.quad_vbo = ctx.buffer(reserve=quad.nbytes, dynamic=True)
        keep(self.quad_vbo)
        self.quad_vao = ctx.vertex_array(self.overlay_program, [(self.quad_vbo, "2f 2f", "in_position", "in_uv")])
        keep(self.quad_vao)
        self._overlay_textures: dict[tuple[int, int], object] = {}

    def _set_camera(self, framing: str, yaw: float, pitch: float) -> None:
        target, visible_height = _FRAMINGS[framing]
        self.model = _rotation(yaw, pitch)
        if target is None:  # the mouth, wherever the head turn puts it
            target = (self.model @ np.append(self.mesh.mouth.origin, 1.0))[:3] + [0.0, -0.05, 0.0]
        fovy = math.radians(24.0)
        distance = 0.5 * visible_height / math.tan(fovy / 2.0) + 0.8
        eye = target + np.array([0.0, 0.0, distance])
        width, height = self.size
        self.view_projection = _perspective(fovy, width / height, 0.5, distance + 5.0) @ _look_at(eye, target)
        self.camera = eye
        self.program["u_model"].write(_gl(self.model))
        self.program["u_view_projection"].write(_gl(self.view_projection))
        self.program["u_camera"].value = tuple(float(v) for v in eye)

    # -- per frame --

    def _morph_weights(self, values, channels: Sequence[str]) -> np.ndarray:
        key = tuple(channels)
        index = self._index_cache.get(key)
        if index is None:
            index = self._index_cache[key] = morph_index(channels)
            if not index:
                logger.warning("none of the %d channels drive the preview head", len(channels))
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if values.shape[0] != len(channels):
            raise RenderError(f"{values.shape[0]} weights for {len(channels)} channels")
        bad = ~np.isfinite(values)
        if bad.any():
            if self.dropped_values == 0:
                logger.warning("non-finite weights are drawn as 0 (counted in dropped_values)")
            self.dropped_values += int(bad.sum())
        return weights_to_morph_vector(values, channels, index=index)

    def _upload_weights(self, morph: np.ndarray) -> None:
        active = np.flatnonzero(np.abs(morph) > 1e-4)[:_MAX_ACTIVE]
        ids = np.zeros(_MAX_ACTIVE, dtype="i4")
        weights = np.zeros(_MAX_ACTIVE, dtype="f4")
        ids[: len(active)] = active
        weights[: len(active)] = morph[active]
        self.program["u_active_count"].value = len(active)
        self.program["u_active"].write(ids.tobytes())
        self.program["u_weights"].write(weights.tobytes())

    def draw(
        self,
        values,
        channels: Sequence[str],
        *,
        target=None,
        overlay: bool = False,
        label: str | None = None,
    ) -> None:
        """Draw one frame into the resolve buffer, then copy it to *target*.

        Parameters
        ----------
        values : array-like [shape=(C,)]
            Weights of one frame, columns named by *channels*.
        channels : sequence of str
            ARKit names; channels without a morph target are ignored.
        target : moderngl.Framebuffer, optional
            Where the finished frame goes as well (a window's framebuffer).
        overlay : bool
            Draw the channel bars (default False).
        label : str, optional
            A tag drawn at the top left (side-by-side tiles).
        """
        import moderngl

        ctx = self.ctx
        self._activate()
        self._upload_weights(self._morph_weights(values, channels))
        self.msaa_fbo.use()
        ctx.viewport = (0, 0, *self._internal)
        ctx.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        self.background_vao.render(moderngl.TRIANGLES, vertices=3)
        ctx.enable(moderngl.DEPTH_TEST)
        self.morph_texture.use(location=0)
        self.vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.DEPTH_TEST)
        height = self._internal[1]
        margin = max(4, height // 60)
        if overlay:
            columns = pick_overlay_channels(channels, self.overlay_channels)
            if columns:
                v = np.asarray(values, dtype=np.float64).reshape(-1)
                panel = draw_channel_bars(
                    [v[c] for c in columns], [channels[c] for c in columns], frame_height=height
                )
                self._blit_image(panel, (margin, height - margin - panel.shape[0]))
        if label:
            self._blit_image(draw_label(label, frame_height=height), (margin, margin))
        ctx.copy_framebuffer(self.resolve_fbo, self.msaa_fbo)
        if target is not None:
            ctx.copy_framebuffer(target, self.resolve_fbo)

    def _blit_image(self, rgba: np.ndarray, top_left: tuple[int, int]) -> None:
        """Blend a premultiplied RGBA image (top row first) at pixel *top_left*."""
        import moderngl

        h, w = rgba.shape[:2]
        width, height = self._internal
        w, h = min(w, width), min(h, height)
        rgba = np.ascontiguousarray(rgba[:h, :w])
        texture = self._overlay_textures.get((w, h))
        if texture is None:
            texture = self.ctx.texture((w, h), 4)
            texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._overlay_textures[(w, h)] = texture
            self._resources.append(texture)
        texture.write(rgba.tobytes())
        x0, y0 = top_left
        left, right = 2 * x0 / width - 1, 2 * (x0 + w) / width - 1
        top, bottom = 1 - 2 * y0 / height, 1 - 2 * (y0 + h) / height
        quad = np.array(
            [[left, bottom, 0, 1], [right, bottom, 1, 1], [left, top, 0, 0], [right, top, 1, 0]], dtype="f4"
        )
        self.quad_vbo.write(quad.tobytes())
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA
        texture.use(location=1)
        self.overlay_program["u_image"].value = 1
        self.quad_vao.render(moderngl.TRIANGLE_STRIP)
        self.ctx.disable(moderngl.BLEND)

    def read(self) -> np.ndarray:
        """The last drawn frame [shape=(H, W, 3), uint8], top row first."""
        width, height = self._internal
        self._activate()
        data = self.resolve_fbo.read(components=3, alignment=1)
        image = np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)[::-1]
        n = self.supersample
        if n > 1:  # box filter down to the output size
            image = image.reshape(height // n, n, width // n, n, 3).mean(axis=(1, 3), dtype=np.float32)
            return (image + 0.5).astype(np.uint8)
        return image.copy()

    def render(
        self, values, channels: Sequence[str], *, overlay: bool = False, label: str | None = None
    ) -> np.ndarray:
        """Draw one frame and return it [shape=(H, W, 3), uint8], top row first."""
        self.draw(values, channels, overlay=overlay, label=label)
        return self.read()

    def render_sequence(
        self, weights: np.ndarray, channels: Sequence[str], *, overlay: bool = True
    ) -> Iterator[np.ndarray]:
        """Frames for a weight sequence [shape=(T, C)], one per row, lazily."""
        weights = _as_sequence(weights, channels)
        for row in weights:
            yield self.render(row, channels, overlay=overlay)

    # -- geometry queries --

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates [shape=(N, 2); x right, y down] of mesh-space *points*."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        clip = np.c_[p, np.ones(len(p))] @ (self.view_projection @ self.model).T
        ndc = clip[:, :2] / clip[:, 3:4]
        width, height = self.size
        return np.stack([(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height], -1)

    def mouth_box(self, values=None, channels: Sequence[str] = (), *, margin: float = 0.02):
        """Pixel box ``(x0, y0, x1, y1)`` round the lips, as posed by *values*.

        The box covers the lips and ``margin`` head units around them; use it
        to look at the mouth region of a rendered frame.
        """
        mesh = self.mesh
        morph = np.zeros(len(MORPH_CHANNELS), dtype=np.float32)
        if values is not None:
            morph = self._morph_weights(values, channels)
        face = mesh.parts["face"]
        params = mesh.params[face]
        lips = np.flatnonzero((params[:, 0] > -margin) & (params[:, 1] < 0.02)) + face.start
        posed = mesh.blend(morph)[lips]
        xy = self.project(posed)
        (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
        width, height = self.size
        return (
            max(0, int(math.floor(x0))),
            max(0, int(math.floor(y0))),
            min(width, int(math.ceil(x1)) + 1),
            min(height, int(math.ceil(y1)) + 1),
        )

    # -- lifetime --

    def _activate(self) -> None:
        # Several standalone contexts may live in one process (tests, side by
        # side tools): make ours current before using it. A window's context
        # is the window's business.
        if self._own_ctx and self.ctx is not None:
            self.ctx.__enter__()

    def release(self) -> None:
        """Free the GL objects (and the context, if this renderer made it)."""
        if getattr(self, "ctx", None) is not None:
            self._activate()
        for resource in reversed(getattr(self, "_resources", [])):
            try:
                resource.release()
            except Exception:
                pass
        self._resources = []
        if self._own_ctx and getattr(self, "ctx", None) is not None:
            try:
                self.ctx.release()
            except Exception:
                pass
            self.ctx = None

    def __enter__(self) -> "FaceRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _as_sequence(weights: np.ndarray, channels: Sequence[str]) -> np.ndarray:
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != len(channels):
        raise RenderError(
            f"weights must have shape (T, {len(channels)}) for {len(channels)} channels, got {weights.shape}"
        )
    return weights


def render_side_by_side(
    sequences: Iterable[tuple[str, np.ndarray, Sequence[str]]],
    *,
    tile_size: tuple[int, int] = (320, 320),
    overlay: bool = True,
    renderer: FaceRenderer | None = None,
) -> Iterator[np.ndarray]:
    """Several weight sequences drawn next to each other, one tile each.

    Parameters
    ----------
    sequences : iterable of (label, weights, channels)
        ``weights`` [shape=(T_i, C_i)] with column names ``channels``; e.g.
        ``[("capture", y, names), ("DAM", dam, names), ("baseline", b, names)]``.
        Sequences of different lengths hold their last frame.
    tile_size : (int, int)
        Size of one tile in pixels (default 320x320).
    overlay : bool
        Channel bars in each tile (default True).
    renderer : FaceRenderer, optional
        A renderer of size *tile_size* to reuse; default: one made here.

    Yields
    ------
    np.ndarray [shape=(H, W * n, 3), uint8]
        One frame per time step, ``max(T_i)`` in all.
    """
    items = [(str(label), _as_sequence(w, ch), tuple(ch)) for label, w, ch in sequences]
    if not items:
        raise RenderError("render_side_by_side needs at least one sequence")
    if any(len(w) == 0 for _, w, _ in items):
        raise RenderError("render_side_by_side: every sequence needs at least one frame")
    own = renderer is None
    if own:
        renderer = FaceRenderer(tile_size)
    elif tuple(renderer.size) != tuple(tile_size):
        raise RenderError(f"renderer size {renderer.size} differs from tile_size {tile_size}")
    try:
        frames = max(len(w) for _, w, _ in items)
        for t in range(frames):
            tiles = [
                renderer.render(w[min(t, len(w) - 1)], ch, overlay=overlay, label=label)
                for label, w, ch in items
            ]
            yield np.concatenate(tiles, axis=1)
    finally:
        if own:
            renderer.release()
