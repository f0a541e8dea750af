"""2D overlay in window pixels (top-left origin): filled rectangles and text rendered with PIL.

Text is rasterised by PIL into an RGBA texture only when the text changes, and blended on the GPU;
each text slot keeps its texture (allocated in steps of 64 x 16 pixels) and rewrites the used
corner of it, so a status line that changes costs one PIL raster and one sub-image upload. The
viewer refreshes the numbers on it (fps, step time) twice a second, not every frame.
"""
from __future__ import annotations

import numpy as np

_RECT_VS = """
#version 330
uniform vec2 u_size;
in vec2 in_pos;               // pixels, y down
in vec4 in_color;
out vec4 v_color;
void main() {
    v_color = in_color;
    gl_Position = vec4(2.0 * in_pos.x / u_size.x - 1.0, 1.0 - 2.0 * in_pos.y / u_size.y, 0.0, 1.0);
}
"""
_RECT_FS = """
#version 330
in vec4 v_color;
out vec4 f_color;
void main() { f_color = v_color; }
"""
_TEX_VS = """
#version 330
uniform vec2 u_size;
uniform vec4 u_rect;          // x, y, w, h in pixels, y down
uniform vec2 u_uv_scale;      // the used part of the slot's texture
in vec2 in_corner;            // [0, 1]^2
out vec2 v_uv;
void main() {
    v_uv = in_corner * u_uv_scale;
    vec2 p = u_rect.xy + in_corner * u_rect.zw;
    gl_Position = vec4(2.0 * p.x / u_size.x - 1.0, 1.0 - 2.0 * p.y / u_size.y, 0.0, 1.0);
}
"""
_TEX_FS = """
#version 330
uniform sampler2D u_tex;
in vec2 v_uv;
out vec4 f_color;
void main() { f_color = texture(u_tex, v_uv); }
"""


def _font():
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=13)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def text_image(lines: list[str], font=None, pad: int = 6, color=(255, 255, 255, 255),
               box=(0, 0, 0, 160)) -> np.ndarray:
    """``[H, W, 4]`` uint8 RGBA image of ``lines`` on a translucent box (row 0 on top). A tab in a
    line starts a second column, aligned across lines (the font is proportional)."""
    from PIL import Image, ImageDraw

    font = font or _font()
    probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
    cells = [ln.split("\t", 1) for ln in lines]

    def width(t: str) -> int:
        return probe.textbbox((0, 0), t or " ", font=font)[2]

    col1 = max((width(c[0]) for c in cells if len(c) == 2), default=0) + 14
    boxes = [probe.textbbox((0, 0), ln.replace("\t", " ") or " ", font=font) for ln in lines]
    lh = max(b[3] - min(b[1], 0) for b in boxes) + 3
    w = max((col1 + width(c[1])) if len(c) == 2 else width(c[0]) for c in cells) + 2 * pad
    h = lh * len(lines) + 2 * pad
    img = Image.new("RGBA", (max(w, 1), max(h, 1)), box)
    d = ImageDraw.Draw(img)
    for i, c in enumerate(cells):
        d.text((pad, pad + i * lh), c[0], font=font, fill=color)
        if len(c) == 2:
            d.text((pad + col1, pad + i * lh), c[1], font=font, fill=color)
    return np.asarray(img)


class Overlay:
    def __init__(self, ctx):
        self.ctx = ctx
        self._rect_prog = ctx.program(vertex_shader=_RECT_VS, fragment_shader=_RECT_FS)
        self._tex_prog = ctx.program(vertex_shader=_TEX_VS, fragment_shader=_TEX_FS)
        self._rect_buf = ctx.buffer(reserve=64 * 6 * 6 * 4, dynamic=True)
        self._rect_vao = ctx.vertex_array(self._rect_prog, [(self._rect_buf, "2f 4f", "in_pos", "in_color")])
        self._quad = ctx.buffer(np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32).tobytes())
        self._tex_vao = ctx.vertex_array(self._tex_prog, [(self._quad, "2f", "in_corner")])
        self._font = _font()
        self._texts: dict[str, list] = {}  # slot -> [lines, texture, (w, h) used]
        self.rasterised = 0  # text images drawn by PIL so far (each a changed text)

    def _blend(self):
        import moderngl

        self.ctx.disable(moderngl.DEPTH_TEST)
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = (moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA)

    def rects(self, size: tuple[int, int], rects: list[tuple[float, float, float, float, tuple]]) -> None:
        """Filled ``(x0, y0, x1, y1, rgba)`` rectangles (pixels, y down), alpha blended."""
        import moderngl

        if not rects:
            return
        v = []
        for x0, y0, x1, y1, c in rects[:64]:
            for x, y in ((x0, y0), (x1, y0), (x0, y1), (x1, y0), (x1, y1), (x0, y1)):
                v.append((x, y, *c))
        self._rect_buf.write(np.asarray(v, np.float32).tobytes())
        self._rect_prog["u_size"].value = (float(size[0]), float(size[1]))
        self._blend()
        self._rect_vao.render(moderngl.TRIANGLES, vertices=len(v))
        self.ctx.disable(moderngl.BLEND)

    def text(self, slot: str, size: tuple[int, int], lines: list[str], x: float, y: float) -> tuple[int, int]:
        """Draw ``lines`` with the top-left corner at ``(x, y)``; returns the box size."""
        import moderngl

        key = tuple(lines)
        cached = self._texts.get(slot)
        if cached is None or cached[0] != key:
            img = np.ascontiguousarray(text_image(list(lines), self._font))
            self.rasterised += 1
            h, w = img.shape[:2]
            if cached is None or cached[1].size[0] < w or cached[1].size[1] < h:
                if cached is not None:
                    cached[1].release()
                tw, th = -(-w // 64) * 64, -(-h // 16) * 16
                # texture row 0 = image row 0 = the quad's top (its v = 0 is drawn at the top)
                tex = self.ctx.texture((tw, th), 4)
                tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
                cached = [key, tex, (w, h)]
                self._texts[slot] = cached
            cached[1].write(img.tobytes(), viewport=(0, 0, w, h))
            cached[0], cached[2] = key, (w, h)
        tex, (w, h) = cached[1], cached[2]
        tex.use(0)
        self._tex_prog["u_tex"].value = 0
        self._tex_prog["u_size"].value = (float(size[0]), float(size[1]))
        self._tex_prog["u_rect"].value = (float(x), float(y), float(w), float(h))
        self._tex_prog["u_uv_scale"].value = (w / tex.size[0], h / tex.size[1])
        self._blend()
        self._tex_vao.render(moderngl.TRIANGLE_STRIP, vertices=4)
        self.ctx.disable(moderngl.BLEND)
        return w, h

    def release(self) -> None:
        for _, tex, _ in self._texts.values():
            tex.release()
        for obj in (self._rect_vao, self._tex_vao, self._rect_buf, self._quad, self._rect_prog, self._tex_prog):
            obj.release()
