"""Headless (EGL) or windowed OpenGL Gaussian splatting with moderngl.

One instanced screen-space quad per Gaussian. The per-Gaussian work is done on the CPU with torch,
with the same code path as the software rasterizer (:func:`dgh_avatar.render.reference.project_gaussians`
and :func:`dgh_avatar.render.reference.gaussian_colors`), so both renderers agree on everything except
the compositing order granularity:

Convention (as :mod:`dgh_avatar.render.rasterize`):
    - Camera: OpenCV (x right, y down, z forward), ``viewmat`` world -> camera, ``K`` pixel
      intrinsics, pixel ``(i, j)`` has its centre at ``(i + 0.5, j + 0.5)``; the returned image
      has row 0 at the top (image ``y`` down), like the software rasterizer's.
    - Projection: EWA, ``cov2d = J W Sigma W^T J^T + 0.3 I`` with the 1.3 x tan(fov/2) clamp of
      ``J``; radius ``ceil(3 sqrt(lambda_max))``; Gaussians with ``z <= near``, ``z >= far``, a
      non-positive determinant or an off-screen square are culled.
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

import numpy as np
import torch

from dgh_avatar.camera import Camera
from dgh_avatar.render.reference import ALPHA_MAX, ALPHA_MIN, EPS2D, gaussian_colors, project_gaussians

_VERTEX_SHADER = """
#version 330
uniform vec2 u_size;          // image width, height in pixels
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
void main() {
    vec2 d = in_corner * in_radius;
    vec2 p = in_mean + d;
    v_d = d;
    v_conic = in_conic;
    v_color = in_color;
    v_opacity = in_opacity;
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
out vec4 f_color;
void main() {
    float sigma = 0.5 * (v_conic.x * v_d.x * v_d.x + v_conic.z * v_d.y * v_d.y) + v_conic.y * v_d.x * v_d.y;
    if (sigma < 0.0) discard;
    float a = min(u_alpha_max, v_opacity * exp(-sigma));
    if (a < u_alpha_min) discard;
    f_color = vec4(v_color * a, a);   // premultiplied
}
"""

_INSTANCE_FLOATS = 10  # mean 2, conic 3, colour 3, opacity 1, radius 1


def create_headless_context():
    """A standalone moderngl context through EGL (no X server needed); raises on failure."""
    import moderngl

    return moderngl.create_standalone_context(require=330, backend="egl")


class GLSplatRenderer:
    """Gaussian splatting with OpenGL (see the module docstring for the conventions).

    ``ctx``: an existing moderngl context (e.g. a window's); by default a headless EGL context is
    created and owned (released by :meth:`release`).
    """

    def __init__(self, ctx=None, eps2d: float = EPS2D):
        import moderngl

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
        self._inst = None  # instance buffer, grown as needed
        self._inst_capacity = 0
        self._vao = None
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
        for obj in (self._vao, self._inst, self._quad, self._fbo, self.prog):
            if obj is not None:
                obj.release()
        if self._fbo is not None:
            for att in self._fbo_attachments:
                att.release()
        self._vao = self._inst = self._quad = self._fbo = self.prog = None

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
            self._fbo = self.ctx.framebuffer(color_attachments=[tex])
            self._fbo_attachments = [tex]
            self._fbo_size = (width, height)
        return self._fbo

    def _upload(self, data: np.ndarray) -> None:
        n = data.shape[0]
        if n > self._inst_capacity:
            if self._vao is not None:
                self._vao.release()
            if self._inst is not None:
                self._inst.release()
            cap = max(1024, 1 << int(np.ceil(np.log2(n))))
            self._inst = self.ctx.buffer(reserve=cap * _INSTANCE_FLOATS * 4, dynamic=True)
            self._inst_capacity = cap
            self._vao = self.ctx.vertex_array(self.prog, [
                (self._quad, "2f", "in_corner"),
                (self._inst, "2f 3f 3f 1f 1f/i", "in_mean", "in_conic", "in_color", "in_opacity", "in_radius"),
            ])
        self._inst.write(np.ascontiguousarray(data, np.float32).tobytes())

    # ------------------------------------------------------------------ per-Gaussian CPU work
    @torch.no_grad()
    def prepare(self, cloud, camera: Camera, sh_degree: int | None = None) -> np.ndarray:
        """Visible Gaussians as instance rows ``[M, 10]`` float32, sorted back to front."""
        if len(cloud) == 0:
            return np.zeros((0, _INSTANCE_FLOATS), np.float32)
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
        rgb = gaussian_colors(means[idx], campos, cloud.sh.detach().float().cpu()[idx], None, sh_degree)
        data = torch.cat([proj.means2d[idx], proj.conics[idx], rgb,
                          cloud.opacities().detach().float().cpu()[idx, None],
                          proj.radii[idx, None].float()], 1).numpy()
        depth = proj.depths[idx].numpy()
        # front to back with ties by index (as the software rasterizer), reversed: back to front
        order = np.argsort(depth, kind="stable")[::-1]
        return np.ascontiguousarray(data[order], np.float32)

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
        mgl = self._moderngl
        fbo = self._framebuffer(W, H)
        fbo.use()
        fbo.viewport = (0, 0, W, H)
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        if data.shape[0]:
            self._upload(data)
            self.prog["u_size"].value = (float(W), float(H))
            self.ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE)
            self.ctx.enable(mgl.BLEND)
            self.ctx.blend_func = (mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA)
            self.ctx.blend_equation = mgl.FUNC_ADD
            self._vao.render(mgl.TRIANGLE_STRIP, vertices=4, instances=data.shape[0])
            self.ctx.disable(mgl.BLEND)
        raw = fbo.read(components=4, dtype="f4", alignment=1)
        return np.frombuffer(raw, np.float32).reshape(H, W, 4)[::-1]  # GL rows are bottom-up

    def render(self, cloud, camera: Camera, background=(0.0, 0.0, 0.0), sh_degree: int | None = None) -> np.ndarray:
        """``[H, W, 3]`` uint8 image (clipped, rounded as :func:`dgh_avatar.render.rasterize.to_uint8`)."""
        rgb, _ = self.render_float(cloud, camera, background, sh_degree)
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
