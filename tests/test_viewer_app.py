"""The viewer: the controls state machine (no window), and the moderngl-window app under Xvfb.

The window tests start their own ``Xvfb`` on a free display number (skipped with a message when
``Xvfb`` is not installed; CI installs it) and drive the window through its event entry points
(pyglet's ``on_key_press`` / ``on_mouse_*`` handlers, which moderngl-window translates), so the
whole path from a window event to the pixels is exercised.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dgh_avatar.viewer.controls import (MOUSE_LEFT, MOUSE_MIDDLE, MOUSE_RIGHT, RENDER_MODES, SLIDER_BAND,
                                        OrbitView, ViewerControls, framing)

W, H = 320, 240


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


# ---------------------------------------------------------------------- controls (no window)
def controls(**kw) -> ViewerControls:
    c = ViewerControls(W, H, **kw)
    c.set_home([0.0, 1.5, 0.0], 1.2)
    return c


def project(c: ViewerControls, point) -> np.ndarray:
    uv, _ = c.camera().project(torch.tensor(np.asarray([point], np.float32)))
    return uv[0].numpy()


def test_orbit_camera_looks_at_the_target_from_the_front():
    c = controls()
    cam = c.camera()
    np.testing.assert_allclose(project(c, c.view.target), [W / 2, H / 2], atol=1e-3)
    eye = cam.position.numpy()
    assert eye[2] > 1.0 and eye[1] > 1.5  # on +z (facing the avatar), slightly above (elevation 10)
    np.testing.assert_allclose(np.linalg.norm(eye - c.view.target), 1.2, rtol=1e-5)
    np.testing.assert_allclose(c.view.eye(), eye, atol=1e-5)


def test_left_drag_orbits_and_right_or_middle_drag_pans():
    c = controls()
    v0 = c.camera().viewmat.clone()
    c.mouse_press(100, 100, MOUSE_LEFT)
    c.mouse_drag(110, 95, 10, -5)
    c.mouse_release(110, 95, MOUSE_LEFT)
    assert c.view.azimuth == pytest.approx(360.0 - 3.0) and c.view.elevation == pytest.approx(10.0 - 1.5)
    assert not torch.allclose(c.camera().viewmat, v0)
    np.testing.assert_allclose(c.view.target, [0.0, 1.5, 0.0])  # orbit keeps the target
    for button in (MOUSE_RIGHT, MOUSE_MIDDLE):
        c = controls()
        p = c.view.target.copy()
        c.mouse_press(100, 100, button)
        c.mouse_drag(120, 90, 20, -10)
        c.mouse_release(120, 90, button)
        # the point that was under the target follows the cursor by the same pixels
        np.testing.assert_allclose(project(c, p), [W / 2 + 20, H / 2 - 10], atol=0.05)
        assert c.view.azimuth == 0.0


def test_wheel_zoom_fly_keys_reset_and_frame():
    c = controls()
    c.scroll(2)
    assert c.view.distance == pytest.approx(1.2 * 0.85 ** 2)
    c.scroll(-2)
    assert c.view.distance == pytest.approx(1.2)
    c.key_press("w")
    c.update(0.5)
    c.key_release("w")
    c.update(0.5)  # released: no more motion
    fwd = c.view.axes()[2]
    np.testing.assert_allclose(c.view.target, np.array([0.0, 1.5, 0.0]) + 0.5 * 1.2 * 0.5 * fwd, atol=1e-9)
    c.key_press("e")
    c.update(1.0)
    c.key_release("e")
    assert c.view.target[1] > 1.5 + 0.29
    c.key_press("d")
    c.update(1.0)
    c.key_release("d")
    assert c.view.target[0] > 0.5  # azimuth 0: camera right is world +x
    c.key_press("r")
    np.testing.assert_allclose(c.view.target, [0.0, 1.5, 0.0])
    assert c.view.distance == pytest.approx(1.2)
    c.key_press("f")
    assert c.take("frame") and not c.take("frame")
    pts = np.random.default_rng(0).normal(size=(500, 3)) * 0.1 + [5.0, 0.0, 0.0]
    c.frame_points(pts)
    t, d = framing(pts, c.view.fov_y)
    np.testing.assert_allclose(c.view.target, t)
    assert c.view.distance == pytest.approx(d)
    # the framed points are all on screen
    uv, z = c.camera().project(torch.tensor(pts, dtype=torch.float32))
    inside = (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H) & (z > 0)
    assert inside.float().mean() > 0.97


def test_timeline_play_step_speed_and_slider():
    c = controls(num_frames=10, fps=10.0)
    assert c.playing and c.frame == 0
    c.update(0.25)
    assert c.frame == 2
    c.key_press("space")
    assert not c.playing
    c.update(1.0)
    assert c.frame == 2
    c.key_press("right")
    c.key_press("right")
    assert c.frame == 4
    c.key_press("left")
    assert c.frame == 3
    c.key_press("left", {"shift"})  # not live: shift does not matter
    assert c.frame == 2
    c.key_press("space")
    c.key_press("+")
    assert c.speed == 2.0
    c.update(0.2)
    assert c.frame == 6  # 0.2 s at 2x and 10 fps
    c.key_press("-")
    c.key_press("-")
    assert c.speed == 0.5
    c.key_press("right")  # stepping pauses
    assert not c.playing and c.frame == 7
    # slider: a left click in the bottom band seeks, a drag scrubs, and neither orbits
    x0, y0, x1, y1 = c.slider_rect()
    assert y0 > H - SLIDER_BAND
    az = c.view.azimuth
    c.mouse_press(x1, H - 5, MOUSE_LEFT)
    assert c.frame == 9
    c.mouse_drag(x0 + (x1 - x0) / 3, H - 5, -100, 0)
    assert c.frame == 3
    c.mouse_drag(x0 - 50, H - 5, -100, 0)
    assert c.frame == 0
    c.mouse_release(x0, H - 5, MOUSE_LEFT)
    assert c.view.azimuth == az
    # above the band a click orbits as usual
    c.mouse_press(160, 100, MOUSE_LEFT)
    c.mouse_drag(170, 100, 10, 0)
    assert c.frame == 0 and c.view.azimuth != az


def test_single_frame_has_no_timeline():
    c = controls(num_frames=1)
    assert not c.playing and not c.has_timeline
    c.key_press("space")
    c.update(1.0)
    assert c.frame == 0 and not c.playing
    c.mouse_press(160, H - 5, MOUSE_LEFT)  # no slider band: orbits
    c.mouse_drag(170, H - 5, 10, 0)
    assert c.view.azimuth != 0.0


def test_layer_toggles_modes_help_screenshot_quit():
    c = controls(layers={0: "body", 1: "hair"})
    assert c.visible_layers() == [0, 1]
    c.key_press("2")
    assert c.visible_layers() == [0]
    c.key_press("1")
    assert c.visible_layers() == []
    c.key_press("2")
    c.key_press("1")
    assert c.visible_layers() == [0, 1]
    c.key_press("9")  # no such layer: ignored
    assert c.visible_layers() == [0, 1]
    seen = [c.mode]
    for _ in RENDER_MODES:
        c.key_press("m")
        seen.append(c.mode)
    assert seen == ["color", "depth", "hair", "strands", "color"]
    assert not c.show_help
    c.key_press("h")
    assert c.show_help
    lines = c.help_lines()
    text = "\n".join(lines)
    for word in ("orbit", "pan", "zoom", "W A S D", "reset", "frame the scene", "play", "step", "speed",
                 "seek", "body / hair", "render mode", "screenshot", "help"):
        assert word in text, word
    c.key_press("p")
    c.key_press("escape")
    assert c.take("screenshot") and c.take("quit") and not c.pending
    status = c.status_line(12.34)
    assert "12.3 fps" in status and "mode color" in status


def test_live_head_follows_mouse_and_keys():
    c = controls(live=True)
    c.mouse_move(0, 0)
    assert c.head_yaw == 0.0  # L not pressed: the mouse does not drive the head
    c.key_press("l")
    assert c.drive_head
    c.mouse_move(W, H / 2)  # right edge: turn right (negative yaw about +y)
    assert c.head_yaw == pytest.approx(-60.0) and c.head_pitch == pytest.approx(0.0)
    c.mouse_move(W / 2, 0)  # top: look up
    assert c.head_yaw == pytest.approx(0.0) and c.head_pitch == pytest.approx(-40.0)
    c.key_press("l")
    c.mouse_move(0, 0)
    assert c.head_pitch == pytest.approx(-40.0)  # mouse released the head
    c.key_press("down")  # live without a timeline: arrows turn the head
    assert c.head_pitch == pytest.approx(-35.0)
    c.key_press("left")
    assert c.head_yaw == pytest.approx(5.0)
    R = c.head_pose().rotation
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert not np.allclose(R, np.eye(3))
    # with a motion (timeline), plain arrows step frames and shift + arrows turn the head
    c = controls(live=True, num_frames=5)
    c.key_press("right")
    assert c.frame == 1 and c.head_yaw == 0.0
    c.key_press("right", {"shift"})
    assert c.frame == 1 and c.head_yaw == pytest.approx(-5.0)
    assert "head yaw" in c.status_line()


def test_orbit_view_axes_are_right_handed():
    v = OrbitView(np.zeros(3), 2.0, azimuth=37.0, elevation=-20.0)
    r, d, f = v.axes()
    np.testing.assert_allclose(np.cross(r, d), f, atol=1e-12)  # OpenCV: x right, y down, z forward
    assert math.isclose(np.linalg.norm(f), 1.0)


# ---------------------------------------------------------------------- Xvfb + window
def _free_display() -> int:
    for n in range(90, 200):
        if not os.path.exists(f"/tmp/.X11-unix/X{n}") and not os.path.exists(f"/tmp/.X{n}-lock"):
            return n
    raise RuntimeError("no free X display number in 90..199")


@pytest.fixture(scope="module")
def xvfb():
    exe = shutil.which("Xvfb") or ("/usr/bin/Xvfb" if os.path.exists("/usr/bin/Xvfb") else None)
    if exe is None:
        pytest.skip("Xvfb is not installed (apt install xvfb); the window tests need an X server")
    n = _free_display()
    proc = subprocess.Popen([exe, f":{n}", "-screen", "0", "640x480x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 20
    while not os.path.exists(f"/tmp/.X11-unix/X{n}"):
        if proc.poll() is not None or time.time() > deadline:
            err = proc.stderr.read().decode(errors="replace")[-500:] if proc.poll() is not None else "timeout"
            proc.kill()
            raise RuntimeError(f"Xvfb :{n} did not start: {err}")
        time.sleep(0.05)
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = f":{n}"
    yield f":{n}"
    if old is None:
        os.environ.pop("DISPLAY", None)
    else:
        os.environ["DISPLAY"] = old
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def toy():
    from dgh_avatar.viewer.sources import toy_live_avatar

    return toy_live_avatar(strands=150, body_gaussians=5000, vertices=16)


@pytest.fixture(scope="module")
def window(xvfb):
    from dgh_avatar.viewer.app import create_window

    wnd = create_window((W, H), title="dgh view test", resizable=False)
    yield wnd
    wnd.close()
    wnd.destroy()


@pytest.fixture(scope="module")
def live_app(window, toy, tmp_path_factory):
    from dgh_avatar.viewer.app import window_app
    from dgh_avatar.viewer.sources import LiveSource

    app = window_app(LiveSource(toy), window, screenshot_dir=tmp_path_factory.mktemp("shots"))
    yield app
    app.release()


def draw(app, wnd, dt=0.0) -> np.ndarray:
    wnd.use()
    app.render_frame(dt)
    img = app.read_pixels()
    wnd.swap_buffers()  # also dispatches pending window events
    return img


def press(wnd, key_attr: str, mods: int = 0) -> None:
    """A key press and release through pyglet's handlers (as from the X server)."""
    code = getattr(wnd.keys, key_attr)
    wnd.on_key_press(code, mods)
    wnd.on_key_release(code, mods)


def reset_app(app) -> None:
    c = app.controls
    c.mode = "color"
    c.visible = {i: True for i in c.visible}
    c.reset()
    c.show_help = False
    app.overlay_enabled = True


def test_window_opens_and_draws_the_toy_scene_with_hair(live_app, window):
    reset_app(live_app)
    assert window.buffer_size == (W, H)
    img = draw(live_app, window)
    assert img.shape == (H, W, 3)
    bg = np.round(np.array(live_app.background) * 255)
    scene = np.abs(img.astype(int) - bg).sum(-1) > 30
    assert scene[40:].mean() > 0.1  # the avatar fills a good part of the frame below the status line
    assert img[:20, :200].std() > 10  # the status text
    live_app.controls.mode = "hair"
    mask = draw(live_app, window)[40:].mean(-1)
    assert (mask > 128).sum() > 300  # hair pixels
    assert (mask > 128).mean() < 0.5  # ...but not everything
    # hiding the hair (key 2) removes them, in the mask and in the colour image
    press(window, "NUMBER_2")
    assert live_app.controls.visible_layers() == [0]
    assert (draw(live_app, window)[40:].mean(-1) > 128).sum() == 0
    live_app.controls.mode = "color"
    no_hair = draw(live_app, window)
    press(window, "NUMBER_2")
    with_hair = draw(live_app, window)
    changed = np.abs(no_hair.astype(int) - with_hair.astype(int)).sum(-1) > 30
    assert changed[40:][mask > 128].mean() > 0.5  # the hair pixels are the ones that changed


def test_window_events_change_camera_frame_layers_and_mode(live_app, window):
    reset_app(live_app)
    c = live_app.controls
    img0 = draw(live_app, window)
    v0 = live_app.current_camera().viewmat.clone()
    # left drag through pyglet's handlers (y from the bottom, button 1 = left)
    window.on_mouse_press(100, H - 100, 1, 0)
    window.on_mouse_drag(200, H - 100, 100, 0, 1, 0)
    window.on_mouse_release(200, H - 100, 1, 0)
    assert c.view.azimuth == pytest.approx(360.0 - 30.0)
    assert not torch.allclose(live_app.current_camera().viewmat, v0)
    img1 = draw(live_app, window)
    assert np.abs(img1.astype(int) - img0.astype(int)).mean() > 2
    d0 = c.view.distance
    window.on_mouse_scroll(160, 120, 0.0, 1.0)
    assert c.view.distance == pytest.approx(0.85 * d0)
    window.on_mouse_press(160, 120, 4, 0)  # pyglet 4 = right: pan
    window.on_mouse_drag(170, 120, 10, 0, 4, 0)
    window.on_mouse_release(170, 120, 4, 0)
    press(window, "R")
    assert c.view.distance == pytest.approx(d0) and c.view.azimuth == 0.0
    assert torch.allclose(live_app.current_camera().viewmat, v0)
    press(window, "M")
    assert c.mode == "depth"
    depth = draw(live_app, window)
    press(window, "M")
    press(window, "M")
    assert c.mode == "strands"
    strands = draw(live_app, window)
    assert np.abs(depth.astype(int) - strands.astype(int)).mean() > 2
    press(window, "M")
    assert c.mode == "color"
    press(window, "H")
    assert c.show_help
    helped = draw(live_app, window)
    assert np.abs(helped.astype(int) - draw_without_help(live_app, window).astype(int)).mean() > 1
    # live: shift + arrows turn the head, the hair follows (the frame changes)
    before = draw(live_app, window)
    hair0 = live_app._frame.cloud.means[live_app._frame.cloud.extras["layer"] == 1].clone()
    for _ in range(4):
        press(window, "LEFT", mods=1)  # pyglet MOD_SHIFT = 1
    assert c.head_yaw == pytest.approx(20.0)
    after = draw(live_app, window)
    hair1 = live_app._frame.cloud.means[live_app._frame.cloud.extras["layer"] == 1]
    from dgh_avatar.motion import HeadPose

    expect = HeadPose.from_euler(yaw=20.0).apply(hair0.numpy())  # the rigid layer turns with the head
    np.testing.assert_allclose(hair1.numpy(), expect, atol=1e-4)
    assert (np.abs(after.astype(int) - before.astype(int)).sum(-1) > 30).sum() > 200
    press(window, "L")
    assert c.drive_head
    window.on_mouse_motion(W, H // 2, 5, 0)
    assert c.head_yaw == pytest.approx(-60.0)
    press(window, "L")
    c.set_head(0.0, 0.0)


def draw_without_help(app, wnd):
    app.controls.show_help = False
    img = draw(app, wnd)
    app.controls.show_help = True
    return img


def test_screenshot_key_writes_the_drawn_frame(live_app, window):
    reset_app(live_app)
    press(window, "P")
    img = draw(live_app, window)
    assert len(live_app.screenshots) == 1
    path = live_app.screenshots[-1]
    assert path.exists() and path.suffix == ".png"
    from PIL import Image

    shot = np.asarray(Image.open(path))
    assert shot.shape == (H, W, 3)
    np.testing.assert_array_equal(shot, img)


def test_window_renderer_matches_the_software_rasterizer(live_app, window):
    from dgh_avatar.render.rasterize import render_cloud, to_uint8

    reset_app(live_app)
    live_app.overlay_enabled = False
    for az in (0.0, 150.0):
        live_app.controls.view.azimuth = az
        img = draw(live_app, window)
        cloud = live_app._frame.cloud
        cam = live_app.current_camera()
        ref = to_uint8(render_cloud(cloud, cam, background=live_app.background, backend="fast").rgb)
        p = psnr(img / 255.0, ref / 255.0)
        print(f"window (pyglet, Xvfb) vs software rasterizer, {W}x{H}, azimuth {az:.0f}: PSNR {p:.2f} dB")
        assert p >= 30.0
    live_app.overlay_enabled = True


@pytest.fixture(scope="module")
def sequence(toy, tmp_path_factory):
    from dgh_avatar.motion import HeadMotion, HeadPose

    yaws = [0.0, 25.0, 50.0]
    poses = [HeadPose.from_euler(yaw=y) for y in yaws]
    motion = HeadMotion(np.stack([p.rotvec for p in poses]), np.zeros((3, 3)), poses[0].pivot, fps=10.0)
    out = tmp_path_factory.mktemp("seq")
    toy.export_sequence(motion, out)
    return out


def test_sequence_timeline_in_the_window(window, sequence):
    from dgh_avatar.viewer.app import window_app
    from dgh_avatar.viewer.sources import SequenceSource

    app = window_app(SequenceSource(sequence), window)
    try:
        c = app.controls
        assert c.num_frames == 3 and c.layers == {0: "body", 1: "hair"}
        press(window, "SPACE")
        assert not c.playing
        f0 = draw(app, window)
        press(window, "RIGHT")
        assert c.frame == 1
        f1 = draw(app, window)
        assert np.abs(f1[40:-40].astype(int) - f0[40:-40].astype(int)).mean() > 0.5  # the head turned
        # click the right end of the slider (y from the bottom in pyglet)
        x0, y0, x1, y1 = c.slider_rect()
        window.on_mouse_press(int(x1), 8, 1, 0)
        window.on_mouse_release(int(x1), 8, 1, 0)
        assert c.frame == 2
        f2 = draw(app, window)
        assert not np.array_equal(f2, f1)
        # the slider knob moved: the bottom band differs between frames 0 and 2
        assert np.abs(f2[-SLIDER_BAND:].astype(int) - f0[-SLIDER_BAND:].astype(int)).sum() > 0
        c.mode = "strands"  # hair Gaussians as line segments
        lines = draw(app, window)
        c.mode = "color"
        assert np.abs(lines.astype(int) - f2.astype(int)).mean() > 0.5
        press(window, "EQUAL")
        assert c.speed == 2.0
        press(window, "SPACE")
        assert c.playing
        draw(app, window, dt=0.05)
        assert c.frame == 0  # 2 + 0.05 s x 2 x 10 fps = 3 -> wraps to 0
    finally:
        app.release()


def test_dgh_view_cli_screenshot_and_headless(xvfb, sequence, tmp_path):
    import json

    from PIL import Image

    from dgh_avatar.cli import main

    out = tmp_path / "view.png"
    rep = tmp_path / "view.json"
    assert main(["view", str(sequence), "--size", f"{W}x{H}", "--frames", "2", "--screenshot", str(out),
                 "--json", str(rep)]) == 0
    img = np.asarray(Image.open(out))
    assert img.shape == (H, W, 3) and img.std() > 5
    info = json.loads(rep.read_text())
    assert info["frames"] == 2 and info["gl"]["renderer"]
    out2 = tmp_path / "headless.png"
    assert main(["view", str(sequence), "--headless", "--size", f"{W}x{H}", "--screenshot", str(out2)]) == 0
    # the same pipeline offscreen (EGL) and in the window give the same first frame
    first = tmp_path / "first.png"
    assert main(["view", str(sequence), "--size", f"{W}x{H}", "--screenshot", str(first)]) == 0
    a = np.asarray(Image.open(first)).astype(np.float64)
    b = np.asarray(Image.open(out2)).astype(np.float64)
    assert psnr(a[40:] / 255, b[40:] / 255) > 40.0
    assert main(["view", "--size", "nope", str(sequence)]) == 2  # usage errors: 2, as argparse's
    assert main(["view"]) == 2
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\n")  # no end_header
    assert main(["view", str(bad), "--headless", "--screenshot", str(tmp_path / "x.png")]) == 1  # unreadable input: 1
