"""BVH motion capture files: parse a skeleton, extract the head rotation, write a minimal rig.

Convention:
    BVH (Biovision Hierarchy) stores a joint tree whose rest pose is given by ``OFFSET`` vectors only:
    in the rest pose every joint frame is aligned with the file's world axes. A joint's local rotation
    is the product of its rotation channels *in the order listed* (intrinsic Euler angles, degrees):
    ``CHANNELS 3 Zrotation Xrotation Yrotation`` means ``R_local = Rz(z) @ Rx(x) @ Ry(y)``, the same as
    ``scipy.spatial.transform.Rotation.from_euler("ZXY", [z, x, y], degrees=True)``. Matrices act on
    column vectors; ``R_global(j) = R_global(parent) @ R_local(j)``, and a joint sits at
    ``p(parent) + R_global(parent) @ (OFFSET + position channels)``.

    The head rotation handed to the hair layer is the head's rotation relative to the upper body:
    ``R_chest_global^-1 @ R_head_global``, where "chest" is the parent of the topmost neck joint. Because
    rest frames coincide with world axes this is simply the product of the local rotations of the
    neck..head chain, it is the identity in the rest pose, and it is expressed in the chest's rest-world
    axes. Mixamo and CMU files are y up with the character facing +z, the avatar's canonical frame; for
    other files pass ``bvh_to_avatar`` (a rotation from file axes to avatar axes), which conjugates the
    rotation: ``M @ R @ M^T``.

    Files are read as text (UTF-8, with or without BOM, falling back to Latin-1), any line ending, tabs or
    spaces. Joint names may contain spaces (3ds Max ``Bip01 Head``). A data section with *more* frames
    than ``Frames:`` says is accepted with a :class:`BvhWarning` and the extra lines are ignored (some
    exporters miscount by one); fewer frames is an error. Each frame must sit on one line.
"""
from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from dgh_avatar.errors import DGHError
from dgh_avatar.motion import DEFAULT_PIVOT, HeadMotion, MotionError

from .bvh_units import BvhUnits, estimate_bvh_units

__all__ = [
    "BvhError",
    "BvhWarning",
    "BvhJoint",
    "BvhSkeleton",
    "parse_bvh",
    "find_head_joint",
    "read_bvh_head_motion",
    "bvh_units",
    "BvhUnits",
    "write_bvh_head_motion",
]


class BvhError(ValueError, DGHError):
    """A BVH file that cannot be read; the message names the file (and line where one applies)."""


class BvhWarning(UserWarning):
    """A BVH file that was read, with something suspicious left behind (e.g. extra frames)."""


_CHANNELS = {n.lower(): n for n in (
    "Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")}


@dataclass
class BvhJoint:
    name: str
    parent: int  # index into BvhSkeleton.joints, -1 for a root
    offset: np.ndarray  # [3] in file units, parent frame
    channels: tuple[str, ...]  # canonical names ("Zrotation", ...) in file order
    channel_start: int  # first column of this joint in BvhSkeleton.motion
    end_site: np.ndarray | None = None  # [3] offset of an End Site child, if any
    line: int = 0  # line of the ROOT/JOINT keyword, for messages


@dataclass
class BvhSkeleton:
    path: Path
    joints: list[BvhJoint]
    frames: int
    frame_time: float  # seconds
    motion: np.ndarray  # [F, C] float64, columns in joint-then-channel order

    @property
    def channel_count(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        """1 / frame_time, snapped to the nearest integer when within 1e-4 relative (0.0333333 -> 30)."""
        f = 1.0 / self.frame_time
        r = round(f)
        return float(r) if r > 0 and abs(f - r) <= 1e-4 * f else f

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def index(self, name: str) -> int:
        """Joint index by name: exact, then case-insensitive, then as a ``namespace:name`` suffix."""
        for pick in (lambda n: n == name, lambda n: n.lower() == name.lower(),
                     lambda n: n.lower().rsplit(":", 1)[-1] == name.lower()):
            for i, j in enumerate(self.joints):
                if pick(j.name):
                    return i
        raise BvhError(f"{self.path}: no joint named {name!r}; joints: {_names_summary(self.names)}")

    def ancestors(self, j: int) -> list[int]:
        """Indices from the root down to ``j`` (inclusive)."""
        chain = []
        while j >= 0:
            chain.append(j)
            j = self.joints[j].parent
        return chain[::-1]

    def local_rotations(self, j: int) -> np.ndarray:  # [F, 3, 3]
        """Local rotation of joint ``j`` per frame (rotation channels multiplied in file order)."""
        joint = self.joints[j]
        R = np.broadcast_to(np.eye(3), (self.frames, 3, 3)).copy()
        for k, ch in enumerate(joint.channels):
            if ch.endswith("rotation"):
                R = R @ _axis_rotation(ch[0], np.deg2rad(self.motion[:, joint.channel_start + k]))
        return R

    def local_translations(self, j: int) -> np.ndarray:  # [F, 3]
        """OFFSET plus the joint's position channels (absent ones count as 0), file units."""
        joint = self.joints[j]
        t = np.broadcast_to(joint.offset, (self.frames, 3)).copy()
        for k, ch in enumerate(joint.channels):
            if ch.endswith("position"):
                t[:, "XYZ".index(ch[0])] += self.motion[:, joint.channel_start + k]
        return t

    def global_transform(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics along root..j: (rotations [F, 3, 3], positions [F, 3]) in file units."""
        R = np.broadcast_to(np.eye(3), (self.frames, 3, 3)).copy()
        p = np.zeros((self.frames, 3))
        for a in self.ancestors(j):
            p = p + np.einsum("fij,fj->fi", R, self.local_translations(a))
            R = R @ self.local_rotations(a)
        return R, p


def _axis_rotation(axis: str, a: np.ndarray) -> np.ndarray:  # a: [F] radians -> [F, 3, 3]
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        m = [o, z, z, z, c, -s, z, s, c]
    elif axis == "Y":
        m = [c, z, s, z, o, z, -s, z, c]
    else:
        m = [c, -s, z, s, c, z, z, z, o]
    return np.stack(m, -1).reshape(a.shape + (3, 3))


def _names_summary(names: Sequence[str], limit: int = 12) -> str:
    shown = ", ".join(repr(n) for n in names[:limit])
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return f"[{shown}{more}]" if names else "(none)"


# --------------------------------------------------------------------------------------- parsing
def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BvhError(f"{path}: cannot read BVH file: {e}") from e
    if not raw.strip():
        raise BvhError(f"{path}: empty file, not a BVH file")
    if b"\x00" in raw[:4096]:
        raise BvhError(f"{path}: binary data, not a BVH (text) file")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


_LINE_SPLIT = re.compile(r"\r\n|\r|\n")
_BRACES = re.compile(r"([{}])")


class _Tokens:
    """Hierarchy tokens with their line numbers; braces are tokens of their own."""

    def __init__(self, path: Path, lines: list[str], first_line: int, end: str):
        self.path = path
        self.end = end  # what follows the hierarchy, for messages
        self.items: list[tuple[str, int, bool]] = []  # (token, line, last on its line)
        for n, line in enumerate(lines, first_line):
            toks = _BRACES.sub(r" \1 ", line).split()
            self.items.extend((t, n, k == len(toks) - 1) for k, t in enumerate(toks))
        self.i = 0
        self.last_line = first_line + len(lines) - 1

    def error(self, msg: str, line: int | None = None) -> BvhError:
        if line is None:
            line = self.items[min(self.i, len(self.items) - 1)][1] if self.items else self.last_line
        return BvhError(f"{self.path}:{line}: {msg}")

    def peek(self) -> tuple[str, int, bool] | None:
        return self.items[self.i] if self.i < len(self.items) else None

    def next(self, what: str) -> tuple[str, int, bool]:
        if self.i >= len(self.items):
            raise BvhError(f"{self.path}:{self.last_line + 1}: unbalanced braces or truncated hierarchy: "
                           f"{self.end} reached, expected {what}")
        tok = self.items[self.i]
        self.i += 1
        return tok

    def number(self, what: str) -> float:
        tok, line, _ = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            raise self.error(f"expected a number for {what}, got {tok!r}", line) from None
        if not math.isfinite(v):
            raise self.error(f"{what} is not finite ({tok!r})", line)
        return v


def _parse_hierarchy(tk: _Tokens) -> list[BvhJoint]:
    joints: list[BvhJoint] = []
    columns = 0

    def parse_joint(kw_line: int, name: str, parent: int) -> None:
        nonlocal columns
        tok, line, _ = tk.next("'{'")
        if tok != "{":
            raise tk.error(f"expected '{{' after joint {name!r}, got {tok!r}", line)
        me = len(joints)
        joint = BvhJoint(name, parent, np.zeros(3), (), columns, None, kw_line)
        joints.append(joint)
        seen_offset = seen_channels = False
        while True:
            tok, line, last = tk.next(f"'}}' closing joint {name!r} (opened at line {kw_line})")
            up = tok.upper()
            if tok == "}":
                break
            if up == "OFFSET":
                if seen_offset:
                    raise tk.error(f"joint {name!r} has a second OFFSET", line)
                joint.offset = np.array([tk.number(f"OFFSET {c} of joint {name!r}") for c in "xyz"])
                seen_offset = True
            elif up == "CHANNELS":
                if seen_channels:
                    raise tk.error(f"joint {name!r} has a second CHANNELS line", line)
                ctok, cline, _ = tk.next("the channel count")
                if not ctok.isdigit():
                    raise tk.error(f"expected the channel count after CHANNELS, got {ctok!r}", cline)
                n = int(ctok)
                if n > 64:
                    raise tk.error(f"joint {name!r} claims {n} channels", cline)
                chans = []
                for _ in range(n):
                    ntok, nline, _ = tk.next(f"{n} channel names for joint {name!r}")
                    canon = _CHANNELS.get(ntok.lower())
                    if canon is None:
                        hint = " (fewer channel names than the count?)" if ntok in "{}" or ntok.upper() in (
                            "JOINT", "END", "OFFSET") else ""
                        raise tk.error(f"joint {name!r}: unknown channel {ntok!r}{hint}; expected "
                                       f"{n} of {sorted(_CHANNELS.values())}", nline)
                    chans.append(canon)
                joint.channels = tuple(chans)
                joint.channel_start = columns
                columns += n
                seen_channels = True
            elif up == "JOINT":
                if not seen_offset:
                    raise tk.error(f"joint {name!r} has no OFFSET before its children", line)
                child = _joint_name(tk, line, last, "JOINT")
                parse_joint(line, child, me)
            elif up == "END":
                site, sline, _ = tk.next("'Site' after 'End'")
                if site.upper() != "SITE":
                    raise tk.error(f"expected 'End Site', got 'End {site}'", sline)
                joint.end_site = _parse_end_site(tk, name, line)
            elif up == "ROOT":
                raise tk.error(f"ROOT inside joint {name!r} (missing '}}' before it?)", line)
            elif up in ("MOTION", "HIERARCHY"):
                raise tk.error(f"{tok} inside joint {name!r}: unbalanced braces", line)
            elif tok == "{":
                raise tk.error(f"unexpected '{{' in joint {name!r}", line)
            else:
                raise tk.error(f"unexpected {tok!r} in joint {name!r}", line)
        if not seen_offset:
            raise tk.error(f"joint {name!r} (line {kw_line}) has no OFFSET", line)

    first = tk.peek()
    if first is None or first[0].upper() != "HIERARCHY":
        line = first[1] if first else 1
        got = f", got {first[0]!r}" if first else ""
        raise BvhError(f"{tk.path}:{line}: not a BVH file (expected 'HIERARCHY'{got})")
    tk.next("HIERARCHY")
    while tk.peek() is not None:
        tok, line, last = tk.next("ROOT")
        if tok.upper() == "ROOT":
            parse_joint(line, _joint_name(tk, line, last, "ROOT"), -1)
        elif tok == "}":
            raise tk.error("unbalanced braces: '}' with no open joint", line)
        else:
            raise tk.error(f"expected ROOT or MOTION, got {tok!r}", line)
    if not joints:
        raise tk.error("the hierarchy has no ROOT joint")
    return joints


def _joint_name(tk: _Tokens, kw_line: int, kw_last: bool, kw: str) -> str:
    """The rest of the keyword's line up to a '{' is the name (names may contain spaces)."""
    parts: list[str] = []
    if not kw_last:
        while True:
            nxt = tk.peek()
            if nxt is None or nxt[1] != kw_line or nxt[0] == "{":
                break
            tk.next("name")
            parts.append(nxt[0])
            if nxt[2]:
                break
    if not parts:
        raise tk.error(f"{kw} without a name", kw_line)
    return " ".join(parts)


def _parse_end_site(tk: _Tokens, parent: str, kw_line: int) -> np.ndarray:
    tok, line, _ = tk.next("'{' after End Site")
    if tok != "{":
        raise tk.error(f"expected '{{' after End Site of {parent!r}, got {tok!r}", line)
    offset = None
    while True:
        tok, line, _ = tk.next(f"'}}' closing End Site of {parent!r} (opened at line {kw_line})")
        if tok == "}":
            break
        if tok.upper() == "OFFSET" and offset is None:
            offset = np.array([tk.number(f"End Site OFFSET {c} of {parent!r}") for c in "xyz"])
        else:
            raise tk.error(f"unexpected {tok!r} in End Site of {parent!r} (only one OFFSET allowed)", line)
    if offset is None:
        raise tk.error(f"End Site of {parent!r} has no OFFSET", line)
    return offset


_FRAMES = re.compile(r"^\s*frames\s*:?\s*(\S*)\s*$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"^\s*frame\s*time\s*:?\s*(\S*)\s*$", re.IGNORECASE)


def _next_content(lines: list[str], i: int) -> int:
    while i < len(lines) and not lines[i].strip():
        i += 1
    return i


def parse_bvh(path: str | os.PathLike) -> BvhSkeleton:
    """Read a BVH file: joints, frame count, frame time and the ``[F, C]`` channel array (float64).

    Raises :class:`BvhError` (``"<file>:<line>: ..."``) for malformed hierarchies, unbalanced braces, a
    missing/invalid ``Frames:`` or ``Frame Time:`` (<= 0), truncated data, a frame line with the wrong
    number of values, non-numeric values and NaN/inf. Extra frame lines beyond ``Frames:`` are ignored
    with a :class:`BvhWarning`. Nothing is allocated from the ``Frames:`` count before the data lines
    are known to exist.
    """
    path = Path(path)
    lines = _LINE_SPLIT.split(_read_text(path))
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    tk = _Tokens(path, lines if motion_at is None else lines[:motion_at], 1,
                 "end of file" if motion_at is None else "MOTION")
    joints = _parse_hierarchy(tk)
    if motion_at is None:
        raise BvhError(f"{path}:{len(lines)}: no MOTION section")
    C = sum(len(j.channels) for j in joints)
    if C == 0:
        raise BvhError(f"{path}: the hierarchy has no CHANNELS, so there is no motion to read")

    # Frames: / Frame Time:
    i = _next_content(lines, motion_at + 1)
    m = _FRAMES.match(lines[i]) if i < len(lines) else None
    if m is None:
        raise BvhError(f"{path}:{i + 1}: expected 'Frames: N' after MOTION")
    if not m.group(1).isdigit():
        raise BvhError(f"{path}:{i + 1}: 'Frames:' needs a non-negative integer, got {m.group(1)!r}")
    frames = int(m.group(1))
    i = _next_content(lines, i + 1)
    m = _FRAME_TIME.match(lines[i]) if i < len(lines) else None
    if m is None:
        raise BvhError(f"{path}:{i + 1}: expected 'Frame Time: seconds' after 'Frames:'")
    try:
        frame_time = float(m.group(1))
    except ValueError:
        raise BvhError(f"{path}:{i + 1}: 'Frame Time:' is not a number: {m.group(1)!r}") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{path}:{i + 1}: 'Frame Time:' must be a positive number of seconds, got {frame_time}")

    # Data: one frame per line. Count lines first, so a huge 'Frames:' fails before any allocation.
    data = [(n + 1, ln) for n, ln in enumerate(lines[i + 1:], i + 1) if ln.strip()]
    if len(data) < frames:
        last = data[-1][0] if data else i + 1
        raise BvhError(f"{path}:{last}: truncated: 'Frames: {frames}' but the file holds only "
                       f"{len(data)} frame lines")
    if len(data) > frames:
        warnings.warn(f"{path}:{data[frames][0]}: 'Frames: {frames}' but {len(data)} frame lines; "
                      f"ignoring the {len(data) - frames} extra lines", BvhWarning, stacklevel=2)
        data = data[:frames]
    # Converted in chunks so that the temporary strings stay small for long captures.
    motion = np.empty((frames, C), np.float64)
    for a in range(0, frames, 4096):
        chunk = data[a:a + 4096]
        rows = [ln.split() for _, ln in chunk]
        for (n, _), row in zip(chunk, rows):
            if len(row) != C:
                kind = "truncated frame" if len(row) < C else "too many values"
                raise BvhError(f"{path}:{n}: {kind}: {len(row)} values, the hierarchy has {C} channels")
        try:
            motion[a:a + len(chunk)] = np.array(rows, dtype=np.float64)
        except ValueError:
            for (n, _), row in zip(chunk, rows):
                for k, v in enumerate(row):
                    try:
                        float(v)
                    except ValueError:
                        raise BvhError(f"{path}:{n}: non-numeric value {v!r} (column {k + 1}: "
                                       f"{_column_name(joints, k)})") from None
            raise
    bad = ~np.isfinite(motion)
    if bad.any():
        f, k = np.argwhere(bad)[0]
        raise BvhError(f"{path}:{data[f][0]}: non-finite value {motion[f, k]} (column {k + 1}: "
                       f"{_column_name(joints, int(k))}); {int(bad.any(1).sum())} frames affected")
    return BvhSkeleton(path, joints, frames, frame_time, motion)


def _column_name(joints: list[BvhJoint], k: int) -> str:
    for j in joints:
        if j.channel_start <= k < j.channel_start + len(j.channels):
            return f"{j.name}.{j.channels[k - j.channel_start]}"
    return "?"


# --------------------------------------------------------------------------------------- head motion
def _short(name: str) -> str:
    """'mixamorig:Head' -> 'head'; 'Bip01 Head' -> 'head'; 'Character1_Head' -> 'head'."""
    return re.split(r"[:|/ ]", name.strip().lower())[-1]


def find_head_joint(skel: BvhSkeleton) -> int:
    """Index of the head joint: a name that is ``Head`` case-insensitively, possibly behind a namespace
    (``mixamorig:Head``, ``Bip01 Head``, ``Character_Head``). The shallowest candidate wins."""
    cands = [i for i, j in enumerate(skel.joints)
             if _short(j.name) == "head" or re.fullmatch(r".*[_.]head", j.name.strip().lower())]
    if not cands:
        raise BvhError(f"{skel.path}: no head joint (looked for 'Head', 'mixamorig:Head', '*:Head'); "
                       f"joints: {_names_summary(skel.names)}; pass joint=NAME")
    return min(cands, key=lambda i: (len(skel.ancestors(i)), i))


def _head_chain(skel: BvhSkeleton, head: int, include_neck: bool) -> list[int]:
    chain = [head]
    if include_neck:
        p = skel.joints[head].parent
        while p >= 0 and "neck" in skel.joints[p].name.lower():
            chain.insert(0, p)
            p = skel.joints[p].parent
    return chain


def read_bvh_head_motion(path: str | os.PathLike, joint: str | None = None, fps: float | None = None,
                         pivot=DEFAULT_PIVOT, include_neck: bool = True, root_motion: bool = False,
                         unit_scale: float | None = None, bvh_to_avatar=None) -> HeadMotion:
    """Head rotation relative to the upper body, as a :class:`HeadMotion` about ``pivot``.

    Args:
        joint: head joint name; found automatically when None (see :func:`find_head_joint`).
        fps: resample (slerp) to this frame rate; None keeps the file's ``1 / Frame Time``.
        pivot: the neck joint in the avatar's canonical frame (metres); the rotation is about it.
        include_neck: compose the neck joints (ancestors of the head whose names contain "neck", e.g.
            CMU ``Neck``/``Neck1``) with the head, i.e. the rotation relative to the chest. When False,
            only the head's own local rotation (relative to its parent) is used.
        root_motion: when True, translations are the world displacement of the chain's pivot joint
            (the topmost neck joint, or the head) since the first frame, times ``unit_scale``, in
            avatar axes; the rotation stays relative to the chest. When False translations are zero.
        unit_scale: metres per file unit for ``root_motion`` (0.01: centimetres, as Mixamo); None
            (default): estimated from the skeleton's root-to-crown length (:func:`bvh_units`), with a
            :class:`BvhWarning` when no common unit makes it a person's.
        bvh_to_avatar: 3x3 rotation from file axes to avatar axes (default identity: y up, faces +z).

    Convention: see the module docstring; the result is ``M @ (R_chest^-1 R_head) @ M^T`` per frame.
    """
    skel = parse_bvh(path)
    path = skel.path
    if skel.frames == 0:
        raise BvhError(f"{path}: 'Frames: 0', no head motion to read")
    M = np.eye(3) if bvh_to_avatar is None else np.asarray(bvh_to_avatar, np.float64)
    if M.shape != (3, 3) or not np.allclose(M @ M.T, np.eye(3), atol=1e-6) or np.linalg.det(M) < 0:
        raise BvhError(f"{path}: bvh_to_avatar must be a 3x3 proper rotation matrix")
    head = skel.index(joint) if joint is not None else find_head_joint(skel)
    chain = _head_chain(skel, head, include_neck)
    R = np.broadcast_to(np.eye(3), (skel.frames, 3, 3)).copy()
    for j in chain:
        R = R @ skel.local_rotations(j)
    R = M @ R @ M.T
    if root_motion:
        if unit_scale is None:
            units = estimate_bvh_units(skel, head)
            if not units.plausible:
                warnings.warn(f"{path}: root motion units {units.how}; pass unit_scale (--unit-scale)", BvhWarning,
                              stacklevel=2)
            unit_scale = units.metres_per_unit
        if not (np.isfinite(unit_scale) and unit_scale > 0):
            raise BvhError(f"{path}: unit_scale must be a positive number of metres per unit, got {unit_scale!r}")
        _, p = skel.global_transform(chain[0])
        trans = (p - p[:1]) @ M.T * float(unit_scale)
    else:
        trans = np.zeros((skel.frames, 3))
    try:
        motion = HeadMotion(Rotation.from_matrix(R).as_rotvec(), trans, pivot, skel.fps)
        if fps is not None:
            motion = motion.resampled(float(fps))
    except MotionError as e:
        raise BvhError(f"{path}: {e}") from e
    return motion


def bvh_units(path: str | os.PathLike, joint: str | None = None) -> BvhUnits:
    """Metres per unit of a BVH file, estimated from its skeleton (see :mod:`.bvh_units`)."""
    skel = parse_bvh(path)
    head = skel.index(joint) if joint is not None else find_head_joint(skel)
    return estimate_bvh_units(skel, head)


# --------------------------------------------------------------------------------------- writing
def write_bvh_head_motion(path: str | os.PathLike, motion: HeadMotion, unit_scale: float = 0.01) -> None:
    """A minimal rig ``Hips -> Spine -> Neck -> Head (End Site)`` carrying ``motion`` (atomic write).

    The head rotation sits on the Head joint (``Zrotation Xrotation Yrotation``), the neck and spine stay
    at rest, and translations go into the Hips position channels, so that
    ``read_bvh_head_motion(path, root_motion=True, unit_scale=unit_scale)`` gives the rotations back
    (and the translations, relative to the first frame). The Neck joint sits at ``motion.pivot``;
    lengths are in file units of ``unit_scale`` metres (default centimetres).
    """
    from dgh_avatar.io_utils import atomic_write

    s = 1.0 / float(unit_scale)
    pivot = np.asarray(motion.pivot, np.float64)
    hips = (pivot - np.array([0.0, 0.45, 0.0])) * s
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal-lock notes; the matrix is still reproduced exactly
        zxy = Rotation.from_rotvec(motion.rotvecs).as_euler("ZXY", degrees=True)
    root = hips + motion.translations * s

    def v(x) -> str:
        return " ".join(f"{float(c):.6f}" for c in x)

    head = f"""HIERARCHY
ROOT Hips
{{
\tOFFSET 0.000000 0.000000 0.000000
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Spine
\t{{
\t\tOFFSET {v(np.array([0, 0.25, 0]) * s)}
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tJOINT Neck
\t\t{{
\t\t\tOFFSET {v(np.array([0, 0.20, 0]) * s)}
\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\t\tJOINT Head
\t\t\t{{
\t\t\t\tOFFSET {v(np.array([0, 0.10, 0]) * s)}
\t\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\t\t\tEnd Site
\t\t\t\t{{
\t\t\t\t\tOFFSET {v(np.array([0, 0.15, 0]) * s)}
\t\t\t\t}}
\t\t\t}}
\t\t}}
\t}}
}}
MOTION
Frames: {len(motion)}
Frame Time: {1.0 / float(motion.fps):.10g}
"""

    def frame_lines() -> Iterator[str]:
        zeros = "0.000000 0.000000 0.000000"
        for f in range(len(motion)):
            yield f"{v(root[f])} {zeros} {zeros} {zeros} {v(zxy[f])}\n"

    with atomic_write(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(head)
            fh.writelines(frame_lines())
