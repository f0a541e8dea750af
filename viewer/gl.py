"""Headless (EGL) or windowed OpenGL Gaussian splatting with moderngl.

One instanced screen-space quad per Gaussian. The per-Gaussian work is done on the CPU, by default in
one fused numba pass (:mod:`dgh_avatar.viewer.gl_prepare`); ``prepare_backend="torch"`` runs the
software rasterizer's own functions (:func:`dgh_avatar.render.reference.project_gaussians`
and :func:`dgh_avatar.render.reference.gaussian_colors`), the reference. Both follow the same rules, so
the GL and software renderers agree on everything except the compositing order granularity:

Convention (as :mod:`dgh_avatar.render.rasterize`):
    - Camera: OpenCV (x right, y down, z forward), ``viewmat`` world -> camera, ``K`` pixel
      intrinsics, pixel ``(i, j)`` has its centre at ``(i + 0.5, j + 0.5)``; the returned image
      has row 0 at the top (image ``y`` down), like the software rasterizer's.
    - Projection: EWA, ``cov2d = J W Sigma W^T J^T + 0.3 I`` with the 1.3 x tan(fov/2) clamp of
      ``J``; radius ``ceil(3 sqrt(lambda_max))``; Gaussians with ``z <= near``, ``z >= far``, a
      non-positive determinant or an off-screen square are culled. Each quad covers the radius
      square or, when smaller, the rectangle around the ellipse where ``alpha >= 1/255`` (along
      its axes); fragments outside the square or below the cutoff are discarded, so both cover
      the same pixels.
    - Colour: ``max(SH(dir) + 0.5, 0)``, ``dir`` = normalised ``mean - camera centre``.
    - Per fragment: ``alpha = min(0.99, o exp(-0.5 d^T Q d))``, discarded below ``1/255``;
      premultiplied colour blended back to front with ``(ONE, ONE_MINUS_SRC_ALPHA)`` into an
      RGBA32F framebuffer cleared to zero, then ``rgb + (1 - alpha) * background``.
    - Differences from the software rasterizer: one global depth sort (stable ascending depth,
      reversed) instead of per-tile lists, the quad covers the radius square only (the tile
      rasterizer also evaluates the tail inside touched tiles), and there is no early stop at
      transmittance ``1e-4``. Images agree to well above 30 dB PSNR.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from dgh_avatar.camera import Camera
from dgh_avatar.render.reference import ALPHA_MAX, ALPHA_MIN, EPS2D, gaussian_colors, project_gaussians

_VERTEX_SHADER = """
#version 330
uniform vec2 u_size;          // image width, height in pixels
uniform float u_alpha_min;
uniform float u_extent_alpha; // the quad covers where o exp(-sigma) >= this (>= u_alpha_min)
in vec2 in_corner;            // quad corner in [-1, 1]^2
in vec2 in_mean;              // projected mean, pixels (OpenCV, y down)
in vec3 in_conic;             // (A, B, C) of the inverse 2D covariance
in vec3 in_color;
in float in_opacity;
in float in_radius;           // pixels
out vec2 v_d;                 // pixel position minus the mean, pixels (y down)
flat out vec3 v_conic;
flat out vec3 v_color;
flat out float v_opacity;
flat out float v_radius;
void main() {
    // The pixels that can show the Gaussian are the radius square intersected with the ellipse
    // where o exp(-sigma) >= alpha_min (the fragment shader discards the rest). Cover them with
    // whichever is smaller: the square, or the rectangle around that ellipse along its axes
    // (much smaller for thin hair Gaussians, whose squares are mostly empty).
    float A = in_conic.x, B = in_conic.y, C = in_conic.z;
    float mid = 0.5 * (A + C);
    float rad = sqrt(max(0.25 * (A - C) * (A - C) + B * B, 0.0));
    float mu1 = mid + rad, mu2 = max(mid - rad, 1e-12);   // eigenvalues of the conic, mu1 >= mu2
    vec2 e1 = abs(B) > 1e-12 * (abs(A) + abs(C)) ? normalize(vec2(B, mu1 - A)) : (A >= C ? vec2(1.0, 0.0) : vec2(0.0, 1.0));
    vec2 e2 = vec2(-e1.y, e1.x);
    float level = 2.0 * log(max(in_opacity / max(u_extent_alpha, u_alpha_min), 1.0));  // 2 sigma at the cutoff
    // half extents (px) along e1, e2; fragments are pixel centres inside the quad, so the ellipse itself
    // (1 % wider against rounding) is enough: no half-pixel pad (a quarter of the fragments at 2k strands)
    float t1 = min(sqrt(level / mu1) * 1.01, 1.415 * in_radius);
    float t2 = min(sqrt(level / mu2) * 1.01, 1.415 * in_radius);
    vec2 d = (t1 * t2 < in_radius * in_radius) ? in_corner.x * t1 * e1 + in_corner.y * t2 * e2
                                               : in_corner * in_radius;
    vec2 p = in_mean + d;
    v_d = d;
    v_conic = in_conic;
    v_color = in_color;
    v_opacity = in_opacity;
    v_radius = in_radius;
    // pixel x in [0, W] -> NDC [-1, 1]; pixel y (down) in [0, H] -> NDC [1, -1] (GL y up)
    gl_Position = vec4(2.0 * p.x / u_size.x - 1.0, 1.0 - 2.0 * p.y / u_size.y, 0.0, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform float u_alpha_max;
uniform float u_alpha_min;
in vec2 v_d;
flat in vec3 v_conic;
flat in vec3 v_color;
flat in float v_opacity;
flat in float v_radius;
out vec4 f_color;
void main() {
    if (abs(v_d.x) > v_radius || abs(v_d.y) > v_radius) discard;  // outside the radius square
    float sigma = 0.5 * (v_conic.x * v_d.x * v_d.x + v_conic.z * v_d.y * v_d.y) + v_conic.y * v_d.x * v_d.y;
    if (sigma < 0.0) discard;
    float a = min(u_alpha_max, v_opacity * exp(-sigma));
    if (a < u_alpha_min) discard;
    f_color = vec4(v_color * a, a);   // premultiplied
}
"""

_INSTANCE_FLOATS = 10  # mean 2, conic 3, colour 3, opacity 1, radius 1
DRAW_CHUNKS = 4  # flushed draws per splat pass (GLSplatRenderer.splat)
MIN_CHUNK_ROWS = 8192  # fewer rows per draw do not pay for a flush


_GL_FLUSH = []


def gl_flush() -> None:
    """``glFlush`` on the current context (moderngl has none): through GLVND's ``libOpenGL`` / ``libGL``,
    which dispatch to the context made current by EGL or a window; a no-op where neither loads."""
    if not _GL_FLUSH:
        import ctypes
        import ctypes.util

        fn = None
        for name in ("libOpenGL.so.0", "libGL.so.1", ctypes.util.find_library("OpenGL"), ctypes.util.find_library("GL")):
            if not name:
                continue
            try:
                fn = ctypes.CDLL(name).glFlush
                fn.restype, fn.argtypes = None, []
                break
            except (OSError, AttributeError):
                fn = None
        _GL_FLUSH.append(fn)
    if _GL_FLUSH[0] is not None:
        _GL_FLUSH[0]()

# Strand lines: world points through the OpenCV camera (see :func:`gl_projection`).
_LINE_VERTEX_SHADER = """
#version 330
uniform mat4 u_mvp;
in vec3 in_pos;
in vec3 in_color;
out vec3 v_color;
void main() {
    v_color = in_color;
    gl_Position = u_mvp * vec4(in_pos, 1.0);
}
"""

_LINE_FRAGMENT_SHADER = """
#version 330
in vec3 v_color;
out vec4 f_color;
void main() { f_color = vec4(v_color, 1.0); }   // opaque, premultiplied
"""

# Fullscreen pass: the premultiplied float image -> display colours over the background.
_COMPOSITE_VERTEX_SHADER = """
#version 330
in vec2 in_corner;
out vec2 v_uv;
void main() {
    v_uv = 0.5 * in_corner + 0.5;
    gl_Position = vec4(in_corner, 0.0, 1.0);
}
"""

_COMPOSITE_FRAGMENT_SHADER = """
#version 330
uniform sampler2D u_image;
uniform vec3 u_background;
uniform int u_mode;           // 0 colour, 1 depth (normalised expected depth in rgb), 2 mask
in vec2 v_uv;
out vec4 f_color;
vec3 ramp(float t) {          // near warm -> far cool
    t = clamp(t, 0.0, 1.0);
    return clamp(vec3(1.5 - 2.0 * t, 1.0 - 2.0 * abs(t - 0.45), 2.0 * t - 0.3), 0.0, 1.0);
}
void main() {
    vec4 c = texture(u_image, v_uv);
    vec3 rgb;
    if (u_mode == 1) {
        rgb = c.a > 1e-3 ? mix(u_background, ramp(c.r / c.a), c.a) : u_background;
    } else if (u_mode == 2) {
        rgb = vec3(c.r);
    } else {
        rgb = c.rgb + (1.0 - c.a) * u_background;
    }
    f_color = vec4(clamp(rgb, 0.0, 1.0), 1.0);
}
"""

COMPOSITE_MODES = {"color": 0, "depth": 1, "mask": 2}


def gl_projection(camera: Camera, depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """The 4x4 clip-space matrix ``P @ viewmat`` of an OpenCV camera (pixel centres at +0.5,
    image y down -> GL y up), so lines land on the same pixels as the splats.

    ``depth_range`` ``(near, far)`` maps to the depth buffer's [0, 1] (default the camera's clip
    planes). Its resolution at depth ``z`` is about ``z^2 / (near 2^24)``: a near plane far below
    the content wastes it, so :meth:`GLSplatRenderer.draw_lines` passes the range of its lines."""
    W, H = camera.width, camera.height
    K = camera.K.double().numpy()
    n, f = (float(camera.near), float(camera.far)) if depth_range is None else map(float, depth_range)
    P = np.zeros((4, 4))
    P[0, 0], P[0, 2] = 2.0 * K[0, 0] / W, 2.0 * K[0, 2] / W - 1.0
    P[1, 1], P[1, 2] = -2.0 * K[1, 1] / H, 1.0 - 2.0 * K[1, 2] / H
    P[2, 2], P[2, 3] = (f + n) / (f - n), -2.0 * f * n / (f - n)
    P[3, 2] = 1.0
    return P @ camera.viewmat.double().numpy()


def line_depth_range(segments: np.ndarray, camera: Camera) -> tuple[float, float]:
    """``(near, far)`` for the depth buffer of ``segments`` [M, 2, 3]: the camera-depth range of
    the parts of them between the camera's clip planes (widened by 1 %), so GL clips lines where
    the splats are culled and the 24-bit depth buffer spans the lines, not ``near .. 1e10``."""
    V = camera.viewmat.double().numpy()
    z = np.asarray(segments, np.float64).reshape(-1, 2, 3) @ V[2, :3] + V[2, 3]  # [M, 2]
    near, far = float(camera.near), float(camera.far)
    seen = np.isfinite(z).all(1) & (z.max(1) > near) & (z.min(1) < far)
    if not seen.any():
        return near, far
    zc = np.clip(z[seen], near, far)
    n = max(near, 0.99 * float(zc.min()))
    f = min(far, 1.01 * float(zc.max()))
    return n, max(f, n * (1.0 + 1e-6), n + 1e-30)


def create_headless_context():
    """A standalone moderngl context through EGL (no X server needed); raises on failure."""
    import moderngl

    return moderngl.create_standalone_context(require=330, backend="egl")


class GLSplatRenderer:
    """Gaussian splatting with OpenGL (see the module docstring for the conventions).

    ``ctx``: an existing moderngl context (e.g. a window's); by default a headless EGL context is
    created and owned (released by :meth:`release`).
    """

    def __init__(self, ctx=None, eps2d: float = EPS2D, prepare_backend: str = "numba", lod_pixels: float = 0.0,
                 draw_chunks: int = DRAW_CHUNKS, extent_alpha: float = ALPHA_MIN):
        import moderngl

        if prepare_backend not in ("numba", "torch"):
            raise ValueError(f"prepare_backend must be 'numba' or 'torch', got {prepare_backend!r}")
        # "numba": the fused pass of dgh_avatar.viewer.gl_prepare (default); "torch": the reference
        # rasterizer's projection and colour functions (same rules, float32 tensors)
        self.prepare_backend = prepare_backend
        # hair level of detail (numba prepare only): segment pairs at most this many pixels apart are
        # drawn as one splat (dgh_avatar.viewer.gl_lod); 0 draws every Gaussian (the exact path)
        self.lod_pixels = float(lod_pixels)
        self.draw_chunks = int(draw_chunks)  # the splat pass in this many flushed draws (:meth:`splat`)
        # each quad covers the ellipse where the splat's alpha is >= this; ALPHA_MIN (default): every pixel
        # that can show it (exact); more drops the faintest fringe and its fragments (the viewer's choice)
        self.extent_alpha = float(extent_alpha)

        self._moderngl = moderngl
        self._owns_ctx = ctx is None
        self.ctx = create_headless_context() if ctx is None else ctx
        self.eps2d = float(eps2d)
        with self.ctx:  # several contexts may live in one thread: make this one current for every GL call
            self._init_gl()

    def _init_gl(self) -> None:
        self.prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.prog["u_alpha_max"].value = ALPHA_MAX
        self.prog["u_alpha_min"].value = ALPHA_MIN
        corners = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]], np.float32)
        self._quad = self.ctx.buffer(corners.tobytes())
        # [instance buffer, its vertex array, capacity in rows] per draw chunk, two sets used in turn: a pass's
        # writes never wait for the previous pass, which the GL may still be drawing (pipelined frames)
        self._chunk_sets: list[list[list]] = [[], []]
        self._chunk_turn = 0
        self._line_prog = None  # strand lines and the display pass are built on first use
        self._line_buf = None
        self._line_vao = None
        self._line_capacity = 0
        self._comp_prog = None
        self._comp_vao = None
        # seconds of the last prepare (of which sort: the depth sort and reorder) / upload / draw (see ``sync``)
        self.timings: dict[str, float] = {}
        self._fbo = None
        self._fbo_size = None

    # ------------------------------------------------------------------ resources
    def info(self) -> dict:
        """GL vendor / renderer / version strings of the context (e.g. renderer 'llvmpipe ...')."""
        with self.ctx:
            i = self.ctx.info
        return {"vendor": i.get("GL_VENDOR"), "renderer": i.get("GL_RENDERER"), "version": i.get("GL_VERSION")}

    def release(self) -> None:
        if self.ctx is None:
            return
        with self.ctx:
            self._release_gl()
        if self._owns_ctx:
            self.ctx.release()
        self.ctx = None

    def _release_gl(self) -> None:
        for obj in [o for chunks in self._chunk_sets for buf, vao, _ in chunks for o in (vao, buf)] + [
                self._line_vao, self._line_buf, self._line_prog, self._comp_vao, self._comp_prog, self._quad, self._fbo,
                self.prog]:
            if obj is not None:
                obj.release()
        if self._fbo is not None:
            for att in self._fbo_attachments:
                att.release()
        self._chunk_sets = [[], []]
        self._quad = self._fbo = self.prog = None
        self._line_vao = self._line_buf = self._line_prog = self._comp_vao = self._comp_prog = None

    def __enter__(self) -> "GLSplatRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _framebuffer(self, width: int, height: int):
        if self._fbo_size != (width, height):
            if self._fbo is not None:
                self._fbo.release()
                for att in self._fbo_attachments:
                    att.release()
            tex = self.ctx.texture((width, height), 4, dtype="f4")
            depth = self.ctx.depth_renderbuffer((width, height))  # only strand lines test depth
            self._fbo = self.ctx.framebuffer(color_attachments=[tex], depth_attachment=depth)
            self._fbo_attachments = [tex, depth]
            self._fbo_size = (width, height)
        return self._fbo

    def _chunk_vao(self, chunks: list, i: int, data: np.ndarray):
        """Chunk ``i``'s vertex array with ``data`` [n, 10] written to its instance buffer (grown as needed)."""
        n = data.shape[0]
        while len(chunks) <= i:
            chunks.append([None, None, 0])
        slot = chunks[i]
        if n > slot[2]:
            for obj in (slot[1], slot[0]):
                if obj is not None:
                    obj.release()
            cap = max(1024, 1 << int(np.ceil(np.log2(n))))
            slot[0] = self.ctx.buffer(reserve=cap * _INSTANCE_FLOATS * 4, dynamic=True)
            slot[1] = self.ctx.vertex_array(self.prog, [
                (self._quad, "2f", "in_corner"),
                (slot[0], "2f 3f 3f 1f 1f/i", "in_mean", "in_conic", "in_color", "in_opacity", "in_radius"),
            ])
            slot[2] = cap
        slot[0].write(np.ascontiguousarray(data, np.float32))
        return slot[1]

    # ------------------------------------------------------------------ per-Gaussian CPU work
    @torch.no_grad()
    def prepare(self, cloud, camera: Camera, sh_degree: int | None = None, colors=None) -> np.ndarray:
        """Visible Gaussians as instance rows ``[M, 10]`` float32, sorted back to front.

        ``colors`` [N, 3] replaces the SH colour (the viewer's depth and mask modes)."""
        t0 = time.perf_counter()
        try:
            return self._prepare(cloud, camera, sh_degree, colors)
        finally:
            self.timings["prepare"] = time.perf_counter() - t0

    def _prepare(self, cloud, camera: Camera, sh_degree, colors) -> np.ndarray:
        if len(cloud) == 0:
            return np.zeros((0, _INSTANCE_FLOATS), np.float32)
        if self.prepare_backend == "numba":
            from .gl_prepare import prepare_rows

            return prepare_rows(cloud, camera, sh_degree, colors, self.eps2d, self.timings, self.lod_pixels)
        means = cloud.means.detach().float().cpu()
        viewmat = camera.viewmat.float()
        K = camera.K.float()
        proj = project_gaussians(means, cloud.quats.detach().float().cpu(), cloud.scales().detach().float().cpu(),
                                 viewmat, K, camera.width, camera.height, camera.near, camera.far, self.eps2d)
        keep = proj.radii > 0
        if not bool(keep.any()):
            return np.zeros((0, _INSTANCE_FLOATS), np.float32)
        idx = torch.nonzero(keep)[:, 0]
        campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
        if colors is not None:
            rgb = torch.as_tensor(colors, dtype=torch.float32).reshape(-1, 3)[idx]
        else:
            rgb = gaussian_colors(means[idx], campos, cloud.sh.detach().float().cpu()[idx], None, sh_degree)
        data = torch.cat([proj.means2d[idx], proj.conics[idx], rgb,
                          cloud.opacities().detach().float().cpu()[idx, None],
                          proj.radii[idx, None].float()], 1).numpy()
        depth = proj.depths[idx].numpy()
        # front to back with ties by index (as the software rasterizer), reversed: back to front
        t = time.perf_counter()
        order = np.argsort(depth, kind="stable")[::-1]
        out = np.ascontiguousarray(data[order], np.float32)
        self.timings["sort"] = time.perf_counter() - t
        return out

    # ------------------------------------------------------------------ rendering
    def render_float(self, cloud, camera: Camera, background=(0.0, 0.0, 0.0),
                     sh_degree: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb [H, W, 3], alpha [H, W])`` float32, rgb composited over ``background``, row 0 on top."""
        W, H = camera.width, camera.height
        bg = np.broadcast_to(np.asarray(background, np.float32).reshape(-1), (3,)).astype(np.float32)
        data = self.prepare(cloud, camera, sh_degree)
        with self.ctx:
            img = self._draw(data, W, H)
        alpha = np.ascontiguousarray(img[..., 3])
        rgb = img[..., :3] + (1.0 - alpha)[..., None] * bg
        return np.ascontiguousarray(rgb, np.float32), alpha

    def _draw(self, data: np.ndarray, W: int, H: int) -> np.ndarray:
        """Blend the instance rows; the premultiplied RGBA framebuffer ``[H, W, 4]``, row 0 on top."""
        fbo = self.splat(data, W, H)
        raw = fbo.read(components=4, dtype="f4", alignment=1)
        return np.frombuffer(raw, np.float32).reshape(H, W, 4)[::-1]  # GL rows are bottom-up

    def splat(self, data: np.ndarray, W: int, H: int, sync: bool = False):
        """Blend instance rows (from :meth:`prepare`) into the renderer's premultiplied RGBA32F
        framebuffer (cleared first) and return it; call with the context current. ``sync``
        waits for the GPU so that ``timings["draw"]`` is the real draw time.

        The rows go out in ``draw_chunks`` draws of consecutive rows (the blend order is unchanged),
        each flushed as soon as it is issued: a GL that rasterizes in its own threads (Mesa's
        llvmpipe bins the triangles in the calling thread and rasterizes a flushed batch in its
        pool) then blends one chunk while this thread shades and bins the next."""
        mgl = self._moderngl
        fbo = self._framebuffer(W, H)
        fbo.use()
        fbo.viewport = (0, 0, W, H)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        t0 = time.perf_counter()
        upload = 0.0
        n = data.shape[0]
        if n:
            self.prog["u_size"].value = (float(W), float(H))
            self.prog["u_extent_alpha"].value = max(float(self.extent_alpha), ALPHA_MIN)
            self.ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE)
            self.ctx.enable(mgl.BLEND)
            self.ctx.blend_func = (mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA)
            self.ctx.blend_equation = mgl.FUNC_ADD
            k = max(1, min(int(self.draw_chunks), -(-n // MIN_CHUNK_ROWS)))
            bounds = [round(i * n / k) for i in range(k + 1)]
            chunks = self._chunk_sets[self._chunk_turn]
            self._chunk_turn = 1 - self._chunk_turn
            for i in range(k):
                tu = time.perf_counter()
                vao = self._chunk_vao(chunks, i, data[bounds[i]:bounds[i + 1]])
                upload += time.perf_counter() - tu
                vao.render(mgl.TRIANGLE_STRIP, vertices=4, instances=bounds[i + 1] - bounds[i])
                if k > 1:
                    gl_flush()
            self.ctx.disable(mgl.BLEND)
        if sync:
            self.ctx.finish()
        self.timings["upload"] = upload
        self.timings["draw"] = time.perf_counter() - t0 - upload
        return fbo

    def draw_lines(self, segments: np.ndarray, colors: np.ndarray, camera: Camera) -> None:
        """Opaque line segments ``[M, 2, 3]`` (world) with ``colors`` ``[M, 3]`` (or ``[3]``) over
        the last :meth:`splat` result, depth-tested among themselves (the splats write no depth)."""
        mgl = self._moderngl
        seg = np.ascontiguousarray(segments, np.float32).reshape(-1, 2, 3)
        m = seg.shape[0]
        if m == 0:
            return
        col = np.broadcast_to(np.asarray(colors, np.float32).reshape(-1, 3), (m, 3))
        verts = np.concatenate([seg, np.repeat(col[:, None], 2, 1)], 2).reshape(-1, 6)
        if self._line_prog is None:
            self._line_prog = self.ctx.program(vertex_shader=_LINE_VERTEX_SHADER, fragment_shader=_LINE_FRAGMENT_SHADER)
        if 2 * m > self._line_capacity:
            for obj in (self._line_vao, self._line_buf):
                if obj is not None:
                    obj.release()
            cap = max(1024, 1 << int(np.ceil(np.log2(2 * m))))
            self._line_buf = self.ctx.buffer(reserve=cap * 6 * 4, dynamic=True)
            self._line_vao = self.ctx.vertex_array(self._line_prog, [(self._line_buf, "3f 3f", "in_pos", "in_color")])
            self._line_capacity = cap
        self._line_buf.write(np.ascontiguousarray(verts, np.float32).tobytes())
        mvp = gl_projection(camera, line_depth_range(seg, camera))
        self._line_prog["u_mvp"].write(mvp.T.astype(np.float32).tobytes())  # column-major
        fbo = self._framebuffer(camera.width, camera.height)
        fbo.use()
        self.ctx.enable(mgl.DEPTH_TEST)
        self._line_vao.render(mgl.LINES, vertices=2 * m)
        self.ctx.disable(mgl.DEPTH_TEST)

    def composite(self, target, viewport, background=(0.0, 0.0, 0.0), mode: str = "color") -> None:
        """Draw the last :meth:`splat` result into ``target`` (e.g. a window's framebuffer) at
        ``viewport`` ``(x, y, w, h)``: ``rgb + (1 - alpha) background`` (``mode`` ``"color"``),
        a colour ramp of ``rgb / alpha`` (``"depth"``: the instance colours held normalised
        depth) or the red channel as grey (``"mask"``)."""
        if self._fbo is None:
            raise RuntimeError("composite: nothing rendered yet (call splat first)")
        if self._comp_prog is None:
            self._comp_prog = self.ctx.program(vertex_shader=_COMPOSITE_VERTEX_SHADER,
                                               fragment_shader=_COMPOSITE_FRAGMENT_SHADER)
            self._comp_vao = self.ctx.vertex_array(self._comp_prog, [(self._quad, "2f", "in_corner")])
        tex = self._fbo_attachments[0]
        tex.filter = (self._moderngl.NEAREST, self._moderngl.NEAREST)
        target.use()
        target.viewport = tuple(int(v) for v in viewport)
        tex.use(0)
        self._comp_prog["u_image"].value = 0
        self._comp_prog["u_background"].value = tuple(float(b) for b in np.broadcast_to(
            np.asarray(background, np.float32).reshape(-1), (3,)))
        self._comp_prog["u_mode"].value = COMPOSITE_MODES[mode]
        self.ctx.disable(self._moderngl.BLEND | self._moderngl.DEPTH_TEST)
        self._comp_vao.render(self._moderngl.TRIANGLE_STRIP, vertices=4)

    def render(self, cloud, camera: Camera, background=(0.0, 0.0, 0.0), sh_degree: int | None = None) -> np.ndarray:
        """``[H, W, 3]`` uint8 image (clipped, rounded as :func:`dgh_avatar.render.rasterize.to_uint8`)."""
        rgb, _ = self.render_float(cloud, camera, background, sh_degree)
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
