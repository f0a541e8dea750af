"""An orthographic line drawing of a strand sequence (``dgh simulate --preview``): front and side
views side by side, the body's vertices as grey dots. A quick look at simulated data, not a
renderer of the hair's appearance (that is :mod:`dgh_avatar.render.strands`)."""
from __future__ import annotations

from pathlib import Path


def render_strands_preview(positions, path: str | Path, body=None, motion=None, size: int = 320,
                           fps: float = 30.0, max_strands: int = 600) -> Path:
    """Orthographic line drawing of strands, front (x-y) and side (z-y) views side by side.

    positions: [T, S, V, 3]. ``.png`` draws 4 frames (first, two middle, last) in a row;
    ``.mp4`` / ``.gif`` every frame. The body's (posed) vertices are drawn as grey dots."""
    import numpy as np
    from PIL import Image, ImageDraw

    P = np.asarray(positions, np.float32)
    T, S = P.shape[:2]
    sel = np.linspace(0, S - 1, min(S, max_strands)).round().astype(int)
    lo = P[:, sel].reshape(-1, 3).min(0)
    hi = P[:, sel].reshape(-1, 3).max(0)
    bv = None
    if body is not None:
        bv = np.asarray(body.vertices, np.float32)[:: max(1, len(body.vertices) // 3000)]
        lo = np.minimum(lo, np.maximum(bv.min(0), lo - 0.3))
        hi = np.maximum(hi, bv.max(0))
    c = (lo + hi) / 2
    half = float((hi - lo).max()) / 2 * 1.08 + 1e-6

    def view(t: int) -> Image.Image:
        img = Image.new("RGB", (2 * size, size), (250, 250, 250))
        d = ImageDraw.Draw(img)
        for k, (ax, flip) in enumerate(((0, 1.0), (2, -1.0))):  # front: x right; side: -z right (face left)
            def proj(p):
                u = (flip * (p[..., ax] - c[ax]) / half * 0.5 + 0.5) * size + k * size
                v = (0.5 - (p[..., 1] - c[1]) / half * 0.5) * size
                return u, v

            if bv is not None:
                pts = bv
                if motion is not None and hasattr(body, "posed_vertices"):
                    pts = np.asarray(body.posed_vertices(motion[min(t, len(motion) - 1)]))[:: max(1, len(body.vertices) // 3000)]
                u, v = proj(pts)
                for x, y in zip(u, v):
                    d.point((float(x), float(y)), fill=(190, 190, 190))
            u, v = proj(P[t, sel])
            for s in range(len(sel)):
                d.line(list(zip(u[s].tolist(), v[s].tolist())), fill=(90, 55, 25), width=1)
        d.text((4, 4), f"frame {t}", fill=(0, 0, 0))
        return img

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".png":
        frames = sorted({0, T // 3, (2 * T) // 3, T - 1})
        imgs = [view(t) for t in frames]
        sheet = Image.new("RGB", (imgs[0].width, imgs[0].height * len(imgs)), (255, 255, 255))
        for i, im in enumerate(imgs):
            sheet.paste(im, (0, i * im.height))
        sheet.save(path)
    elif path.suffix.lower() in (".mp4", ".gif"):
        import imageio

        imageio.mimsave(path, [np.asarray(view(t)) for t in range(T)], fps=fps) if path.suffix.lower() == ".mp4" \
            else imageio.mimsave(path, [np.asarray(view(t)) for t in range(T)], duration=1.0 / fps)
    else:
        raise ValueError(f"--preview {path}: use .png, .mp4 or .gif")
    return path
