"""The viewer's camera / timeline / display state machine, independent of any window.

:class:`ViewerControls` takes window-neutral events (key names, mouse positions in pixels with the
origin at the top left and y down, wheel steps, elapsed time) and keeps everything a frame depends
on: the orbit camera, the sequence timeline, visible layers, the render mode, the help overlay, the
head pose in live mode, and pending one-shot actions (frame the scene, screenshot, quit). The window
code (:mod:`dgh_avatar.viewer.app`) only translates its events into these calls, so the whole
interaction logic is unit-testable without a GL context.

Convention:
    - Orbit camera around ``target``: ``azimuth`` 0 puts the camera on +z (facing the avatar),
      ``elevation`` positive looks from above; :meth:`camera` returns an OpenCV
      :class:`~dgh_avatar.camera.Camera` (as :meth:`Camera.orbit`).
    - Mouse: left drag orbits, right or middle drag pans (the point under the target follows the
      cursor), the wheel zooms (``distance *= 0.85 ** steps``). A left press inside the timeline
      band at the bottom seeks instead, and dragging there scrubs.
    - Key names are lower-case strings: letters, digits, ``"space" "left" "right" "up" "down"
      "+" "-" "escape"``; modifiers a set of ``"shift" "ctrl" "alt"``.
    - Head pose (live mode): yaw / pitch in degrees, clamped to +-60 / +-40, about the neck pivot.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Literal

import numpy as np

RenderMode = Literal["color", "depth", "hair", "strands"]
RENDER_MODES: tuple[RenderMode, ...] = ("color", "depth", "hair", "strands")
MOUSE_LEFT, MOUSE_RIGHT, MOUSE_MIDDLE = 1, 2, 3  # moderngl-window's button ids
SLIDER_BAND = 28  # pixels at the bottom of the window that belong to the timeline
SLIDER_MARGIN = 12
ORBIT_DEG_PER_PIXEL = 0.3
ZOOM_PER_STEP = 0.85
SPEEDS = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
YAW_LIMIT, PITCH_LIMIT = 60.0, 40.0
ZOOM_RANGE = (1e-4, 1e4)  # the wheel zooms between these multiples of the framed distance

KEY_HELP: tuple[tuple[str, str], ...] = (
    ("left drag", "orbit"),
    ("right/middle drag", "pan"),
    ("wheel", "zoom"),
    ("W A S D / Q E", "fly forward, left, back, right / down, up"),
    ("R", "reset view"),
    ("F", "frame the scene"),
    ("space", "play / pause"),
    ("left / right", "step one frame"),
    ("+ / -", "playback speed"),
    ("click/drag bottom bar", "seek"),
    ("1 / 2", "toggle body / hair"),
    ("M", "render mode: colour, depth, hair mask, strands"),
    ("L", "live: drive the head with the mouse"),
    ("shift + arrows", "live: turn / nod the head"),
    ("P", "screenshot (PNG)"),
    ("H", "this help"),
    ("esc", "quit"),
)


@dataclass
class OrbitView:
    target: np.ndarray  # [3] world point the camera looks at
    distance: float
    azimuth: float = 0.0  # degrees; 0 = camera on +z
    elevation: float = 10.0  # degrees
    fov_y: float = 40.0  # degrees

    def copy(self) -> "OrbitView":
        return replace(self, target=np.array(self.target, np.float64))

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera (right, down, forward) in world coordinates (OpenCV axes)."""
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        back = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        fwd = -back
        right = np.cross(fwd, [0.0, 1.0, 0.0])
        right /= max(np.linalg.norm(right), 1e-12)
        down = np.cross(fwd, right)
        return right, down, fwd

    def eye(self) -> np.ndarray:
        return self.target - self.distance * self.axes()[2]


def framing(means: np.ndarray, fov_y: float, aspect: float = 1.0) -> tuple[np.ndarray, float]:
    """(target, distance) that fit the robust (1st-99th percentile) bounds of ``means`` [N, 3]
    (:func:`dgh_avatar.camera.frame_points`; scale-covariant, so scenes in any units frame alike)."""
    from dgh_avatar.camera import frame_points

    return frame_points(means, fov_y, aspect)


def format_rate(fps: float) -> str:
    """Frame rate for the status line: ``"12.3 fps"``; below 1 fps also the seconds per frame
    (``"0.079 fps (12.7 s/frame)"``), never a rounded-away ``"0.0 fps"``."""
    if not math.isfinite(fps) or fps <= 0:
        return "-- fps"
    if fps >= 1.0:
        return f"{fps:.1f} fps"
    return f"{fps:.2g} fps ({1.0 / fps:.1f} s/frame)"


class ViewerControls:
    """See the module docstring. ``layers``: id -> name of the scene's layers (body = 0)."""

    def __init__(self, width: int, height: int, num_frames: int = 1, fps: float = 30.0, live: bool = False,
                 layers: dict[int, str] | None = None, view: OrbitView | None = None):
        self.width, self.height = int(width), int(height)
        self.num_frames = max(int(num_frames), 1)
        self.fps = float(fps) if fps and fps > 0 else 30.0
        self.live = bool(live)
        self.layers = dict(layers or {0: "body", 1: "hair"})
        self.visible = {i: True for i in self.layers}
        self.home = view.copy() if view is not None else OrbitView(np.zeros(3), 2.0)
        self.view = self.home.copy()
        self.mode: RenderMode = "color"
        self.show_help = False
        self.frame = 0
        self.playing = self.num_frames > 1
        self.speed = 1.0
        self._clock = 0.0  # seconds into the sequence
        self.drive_head = False  # live: the mouse position sets the head pose
        self.head_yaw = 0.0
        self.head_pitch = 0.0
        self.head_touched = False  # the user set the head pose (overrides a motion file)
        self.pending: set[str] = set()  # one-shot actions for the app: "frame", "screenshot", "quit"
        self.buttons: set[int] = set()
        self._scrubbing = False
        self._held: set[str] = set()
        self.fly_speed = 0.5  # in units of the view distance per second

    # ------------------------------------------------------------------ derived state
    def camera(self, near: float | None = None, far: float | None = None, bounds=None):
        """The orbit camera; clip planes as :meth:`Camera.look_at` (from ``bounds`` [M, 3] when
        given, else ``near = 1e-3 x distance`` and no far culling) unless ``near`` / ``far`` given."""
        from dgh_avatar.camera import Camera

        v = self.view
        return Camera.orbit(v.target, v.distance, v.azimuth, v.elevation, width=self.width, height=self.height,
                            fov_y_deg=v.fov_y, near=near, far=far, bounds=bounds)

    def visible_layers(self) -> list[int]:
        return [i for i, on in self.visible.items() if on]

    def head_pose(self):
        from dgh_avatar.motion import HeadPose

        return HeadPose.from_euler(yaw=self.head_yaw, pitch=self.head_pitch)

    @property
    def has_timeline(self) -> bool:
        return self.num_frames > 1

    def slider_rect(self) -> tuple[float, float, float, float]:
        """Track of the timeline ``(x0, y0, x1, y1)`` in pixels (top-left origin)."""
        y = self.height - SLIDER_BAND / 2
        return (SLIDER_MARGIN, y - 3, self.width - SLIDER_MARGIN, y + 3)

    def slider_fraction(self) -> float:
        return self.frame / max(self.num_frames - 1, 1)

    def help_lines(self) -> list[str]:
        """One ``"keys\tmeaning"`` line per binding (the overlay aligns the tab)."""
        return [f"{k}\t{v}" for k, v in KEY_HELP]

    def status_line(self, fps: float | None = None) -> str:
        parts = [f"mode {self.mode}", "layers " + " ".join(
            (n if self.visible.get(i) else f"-{n}") for i, n in sorted(self.layers.items()))]
        if self.has_timeline:
            parts.append(f"frame {self.frame + 1}/{self.num_frames} x{self.speed:g}"
                         + ("" if self.playing else " paused"))
        if self.live:
            parts.append(f"head yaw {self.head_yaw:+.0f} pitch {self.head_pitch:+.0f}"
                         + (" [mouse]" if self.drive_head else ""))
        if fps is not None:
            parts.append(format_rate(fps))
        parts.append("H: help")
        return "  |  ".join(parts)

    # ------------------------------------------------------------------ view commands
    def resize(self, width: int, height: int) -> None:
        self.width, self.height = max(int(width), 1), max(int(height), 1)

    def set_home(self, target, distance: float) -> None:
        """The framed view R returns to (and the current view)."""
        self.home = replace(self.home, target=np.asarray(target, np.float64), distance=float(distance))
        self.view = self.home.copy()

    def frame_points(self, means: np.ndarray) -> None:
        """F: keep the direction, move the target and distance to fit ``means`` [N, 3]."""
        t, d = framing(means, self.view.fov_y, self.width / self.height)
        self.view.target, self.view.distance = t, d

    def reset(self) -> None:
        self.view = self.home.copy()

    def orbit(self, dx: float, dy: float) -> None:
        self.view.azimuth = (self.view.azimuth - ORBIT_DEG_PER_PIXEL * dx) % 360.0
        self.view.elevation = float(np.clip(self.view.elevation + ORBIT_DEG_PER_PIXEL * dy, -89.0, 89.0))

    def pan(self, dx: float, dy: float) -> None:
        right, down, _ = self.view.axes()
        per_pixel = 2.0 * self.view.distance * math.tan(math.radians(self.view.fov_y) / 2) / self.height
        self.view.target = self.view.target - per_pixel * (dx * right + dy * down)

    def zoom(self, steps: float) -> None:
        # the limits follow the framed (home) distance: scenes come in any units
        h = self.home.distance
        self.view.distance = float(np.clip(self.view.distance * ZOOM_PER_STEP ** steps, ZOOM_RANGE[0] * h,
                                           ZOOM_RANGE[1] * h))

    def fly(self, forward: float, right: float, up: float) -> None:
        """Move the camera and its target together (distances in world units)."""
        r, _, f = self.view.axes()
        self.view.target = self.view.target + forward * f + right * r + up * np.array([0.0, 1.0, 0.0])

    # ------------------------------------------------------------------ timeline
    def seek(self, frame: int) -> None:
        self.frame = int(np.clip(frame, 0, self.num_frames - 1))
        self._clock = self.frame / self.fps

    def step_frames(self, n: int) -> None:
        self.playing = False
        self.seek((self.frame + n) % self.num_frames)

    def seek_x(self, x: float) -> None:
        x0, _, x1, _ = self.slider_rect()
        f = float(np.clip((x - x0) / max(x1 - x0, 1e-9), 0.0, 1.0))
        self.seek(round(f * (self.num_frames - 1)))

    def change_speed(self, direction: int) -> None:
        i = int(np.argmin([abs(s - self.speed) for s in SPEEDS]))
        self.speed = SPEEDS[int(np.clip(i + direction, 0, len(SPEEDS) - 1))]

    def in_slider(self, x: float, y: float) -> bool:
        return self.has_timeline and y >= self.height - SLIDER_BAND and 0 <= x <= self.width

    # ------------------------------------------------------------------ events
    def key_press(self, key: str, mods: Iterable[str] = ()) -> None:
        mods = set(mods)
        k = key.lower()
        if k in ("w", "a", "s", "d", "q", "e"):
            self._held.add(k)
            return
        if k in ("up", "down", "left", "right") and (self.live and ("shift" in mods or not self.has_timeline)):
            dyaw = {"left": 5.0, "right": -5.0}.get(k, 0.0)
            dpitch = {"up": -5.0, "down": 5.0}.get(k, 0.0)
            self.set_head(self.head_yaw + dyaw, self.head_pitch + dpitch)
            return
        if k == "left":
            self.step_frames(-1)
        elif k == "right":
            self.step_frames(1)
        elif k == "space":
            if self.has_timeline:
                self.playing = not self.playing
        elif k in ("+", "="):
            self.change_speed(1)
        elif k == "-":
            self.change_speed(-1)
        elif k == "r":
            self.reset()
        elif k == "f":
            self.pending.add("frame")
        elif k == "h":
            self.show_help = not self.show_help
        elif k == "m":
            self.mode = RENDER_MODES[(RENDER_MODES.index(self.mode) + 1) % len(RENDER_MODES)]
        elif k == "p":
            self.pending.add("screenshot")
        elif k == "l" and self.live:
            self.drive_head = not self.drive_head
        elif k == "escape":
            self.pending.add("quit")
        elif k.isdigit() and k != "0":
            lid = int(k) - 1
            if lid == 1 and lid not in self.visible:
                return
            if lid in self.visible:
                self.visible[lid] = not self.visible[lid]
            # "2" toggles every non-body layer when the scene has several
            if lid == 1:
                for i in self.visible:
                    if i >= 2:
                        self.visible[i] = self.visible[1]

    def key_release(self, key: str, mods: Iterable[str] = ()) -> None:
        self._held.discard(key.lower())

    def set_head(self, yaw: float, pitch: float) -> None:
        self.head_yaw = float(np.clip(yaw, -YAW_LIMIT, YAW_LIMIT))
        self.head_pitch = float(np.clip(pitch, -PITCH_LIMIT, PITCH_LIMIT))
        self.head_touched = True

    def mouse_press(self, x: float, y: float, button: int) -> None:
        self.buttons.add(button)
        if button == MOUSE_LEFT and self.in_slider(x, y):
            self._scrubbing = True
            self.playing = False
            self.seek_x(x)

    def mouse_release(self, x: float, y: float, button: int) -> None:
        self.buttons.discard(button)
        if button == MOUSE_LEFT:
            self._scrubbing = False

    def mouse_drag(self, x: float, y: float, dx: float, dy: float) -> None:
        if self._scrubbing:
            self.seek_x(x)
        elif MOUSE_LEFT in self.buttons:
            self.orbit(dx, dy)
        elif MOUSE_RIGHT in self.buttons or MOUSE_MIDDLE in self.buttons:
            self.pan(dx, dy)
        self.mouse_move(x, y, dx, dy)

    def mouse_move(self, x: float, y: float, dx: float = 0.0, dy: float = 0.0) -> None:
        if self.live and self.drive_head and not self.buttons:
            u = 2.0 * x / self.width - 1.0
            v = 2.0 * y / self.height - 1.0
            self.set_head(-u * YAW_LIMIT, v * PITCH_LIMIT)

    def scroll(self, steps: float) -> None:
        self.zoom(steps)

    def update(self, dt: float) -> None:
        """Advance held fly keys and playback by ``dt`` seconds."""
        dt = max(float(dt), 0.0)
        if self._held:
            s = self.fly_speed * self.view.distance * dt
            h = self._held
            self.fly(s * (("w" in h) - ("s" in h)), s * (("d" in h) - ("a" in h)), s * (("e" in h) - ("q" in h)))
        if self.playing and self.has_timeline:
            self._clock += dt * self.speed
            self.frame = int(self._clock * self.fps) % self.num_frames

    def take(self, action: str) -> bool:
        """Pop a pending one-shot action."""
        if action in self.pending:
            self.pending.discard(action)
            return True
        return False
