"""BVH adapter: hand-made files with known answers, the real Mixamo file, round trips, bad inputs."""
from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dgh_avatar.adapters.bvh import (
    BvhError,
    BvhWarning,
    find_head_joint,
    parse_bvh,
    read_bvh_head_motion,
    write_bvh_head_motion,
)
from dgh_avatar.motion import DEFAULT_PIVOT, HeadMotion, HeadPose, random_motion

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MIXAMO = DATA / "bvh_mixamo_rig_test_freebvh.bvh"


def rig(head_order: str = "Zrotation Xrotation Yrotation", neck_order: str | None = None,
        spine_order: str = "Zrotation Xrotation Yrotation", head: str = "Head", neck: str = "Neck",
        frames: list[list[float]] | None = None, frame_time: float = 1 / 30, eol: str = "\n") -> str:
    """Hips(6) -> Spine(3) -> Neck(3) -> Head(3) -> End Site. frames: rows of 15 values."""
    neck_order = neck_order or head_order
    frames = frames if frames is not None else [[0.0] * 15]
    text = f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {{
    OFFSET 0 20 0
    CHANNELS 3 {spine_order}
    JOINT {neck}
    {{
      OFFSET 0 25 2
      CHANNELS 3 {neck_order}
      JOINT {head}
      {{
        OFFSET 0 10 1
        CHANNELS 3 {head_order}
        End Site
        {{
          OFFSET 0 15 0
        }}
      }}
    }}
  }}
}}
MOTION
Frames: {len(frames)}
Frame Time: {frame_time:.8f}
""" + "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in frames)
    return text.replace("\n", eol)


def frame(hips_pos=(0, 100, 0), hips=(0, 0, 0), spine=(0, 0, 0), neck=(0, 0, 0), head=(0, 0, 0)):
    return [*hips_pos, *hips, *spine, *neck, *head]


def write(tmp_path: Path, text: str, name: str = "t.bvh") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8"))
    return p


def euler_yxz(motion: HeadMotion, i: int = 0) -> np.ndarray:
    """(yaw, pitch, roll) in degrees, the HeadPose.from_euler convention."""
    return Rotation.from_rotvec(motion.rotvecs[i]).as_euler("YXZ", degrees=True)


# ----------------------------------------------------------------------------------------- parsing
def test_parse_structure(tmp_path):
    p = write(tmp_path, rig(frames=[frame(head=(1, 2, 3)), frame(neck=(4, 5, 6))]))
    s = parse_bvh(p)
    assert s.names == ["Hips", "Spine", "Neck", "Head"]
    assert [j.parent for j in s.joints] == [-1, 0, 1, 2]
    assert s.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert [j.channel_start for j in s.joints] == [0, 6, 9, 12]
    np.testing.assert_allclose(s.joints[2].offset, [0, 25, 2])
    np.testing.assert_allclose(s.joints[3].end_site, [0, 15, 0])
    assert s.joints[2].end_site is None
    assert s.frames == 2 and s.motion.shape == (2, 15) and s.motion.dtype == np.float64
    assert s.fps == 30.0 and s.frame_time == pytest.approx(1 / 30)
    np.testing.assert_allclose(s.motion[0, 12:], [1, 2, 3])
    np.testing.assert_allclose(s.motion[1, 9:12], [4, 5, 6])


def test_parse_whitespace_crlf_bom_and_names_with_spaces(tmp_path):
    text = rig(head="Bip01 Head", neck="Bip01 Neck", frames=[frame(head=(0, 0, 30))], eol="\r\n")
    text = "\ufeff" + text.replace("  ", "\t").replace("CHANNELS 3", "CHANNELS\t3 ").replace("Frames: ", "Frames:\t")
    # Braces on the keyword line and a one-line End Site, as some exporters write them.
    text = text.replace("End Site\r\n\t\t\t\t{\r\n\t\t\t\t\tOFFSET 0 15 0\r\n\t\t\t\t}", "End Site { OFFSET 0 15 0 }")
    text = text.replace("ROOT Hips\r\n{", "ROOT Hips {")
    p = write(tmp_path, text)
    s = parse_bvh(p)
    assert s.names == ["Hips", "Spine", "Bip01 Neck", "Bip01 Head"]
    np.testing.assert_allclose(s.joints[3].end_site, [0, 15, 0])
    assert s.joints[find_head_joint(s)].name == "Bip01 Head"
    m = read_bvh_head_motion(p)
    assert euler_yxz(m)[0] == pytest.approx(30, abs=1e-9)


def test_lowercase_channel_names_and_old_mac_line_endings(tmp_path):
    text = rig(head_order="zrotation xrotation yrotation", frames=[frame(head=(0, 0, 30))], eol="\r")
    m = read_bvh_head_motion(write(tmp_path, text))
    assert euler_yxz(m)[0] == pytest.approx(30, abs=1e-9)


# ----------------------------------------------------------------------------------------- known answers
def test_head_yaw_30_zxy(tmp_path):
    p = write(tmp_path, rig(frames=[frame(head=(0, 0, 30))]))  # Z X Y -> the Y channel is 30
    m = read_bvh_head_motion(p)
    assert len(m) == 1 and m.fps == 30.0
    np.testing.assert_allclose(m.rotvecs[0], [0, np.deg2rad(30), 0], atol=1e-12)
    np.testing.assert_allclose(euler_yxz(m), [30, 0, 0], atol=1e-9)
    np.testing.assert_allclose(m.translations, 0)
    np.testing.assert_allclose(m.pivot, DEFAULT_PIVOT)
    # Yaw turns the face (+z) towards +x: a point in front of the pivot moves to +x.
    nose = np.asarray(DEFAULT_PIVOT) + [0, 0.1, 0.1]
    assert m[0].apply(nose)[0] > 0.04


def test_neck_plus_head_pitch_compose(tmp_path):
    p = write(tmp_path, rig(frames=[frame(neck=(0, 10, 0), head=(0, 20, 0))]))  # X channels
    m = read_bvh_head_motion(p)
    np.testing.assert_allclose(m.rotvecs[0], [np.deg2rad(30), 0, 0], atol=1e-12)
    np.testing.assert_allclose(euler_yxz(m), [0, 30, 0], atol=1e-9)
    only_head = read_bvh_head_motion(p, include_neck=False)
    np.testing.assert_allclose(only_head.rotvecs[0], [np.deg2rad(20), 0, 0], atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_channel_order_matches_scipy_intrinsic(tmp_path, order):
    chans = " ".join(f"{a}rotation" for a in order)
    angles = np.array([[25.0, -40.0, 60.0], [-170.0, 80.0, 5.0], [10.0, 89.0, -33.0]])
    p = write(tmp_path, rig(head_order=chans, frames=[frame(head=a) for a in angles]))
    m = read_bvh_head_motion(p)
    want = Rotation.from_euler(order, angles, degrees=True)  # uppercase = intrinsic: R = R1 R2 R3
    got = Rotation.from_rotvec(m.rotvecs)
    assert np.all((got.inv() * want).magnitude() < 1e-10)


def test_channel_order_with_interleaved_positions(tmp_path):
    """Six-channel joints (positions mixed into the rotation list) still compose rotations in order."""
    text = rig().replace("CHANNELS 3 Zrotation Xrotation Yrotation\n        End",
                         "CHANNELS 6 Yrotation Xposition Xrotation Yposition Zposition Zrotation\n        End")
    text = text.replace("Frames: 1", "Frames: 1").rsplit("\n", 2)[0] + "\n"
    row = [0, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0] + [30, 5, -20, 6, 7, 45]
    p = write(tmp_path, text + " ".join(map(str, row)) + "\n")
    m = read_bvh_head_motion(p)
    want = Rotation.from_euler("YXZ", [30, -20, 45], degrees=True)
    assert (Rotation.from_rotvec(m.rotvecs[0]).inv() * want).magnitude() < 1e-10


def test_chest_rotation_does_not_leak(tmp_path):
    rows = [frame(hips=(20, -30, 40), spine=(15, 25, -35)),
            frame(hips=(20, -30, 40), spine=(15, 25, -35), head=(0, 0, 30))]
    m = read_bvh_head_motion(write(tmp_path, rig(frames=rows)))
    np.testing.assert_allclose(m.rotvecs[0], 0, atol=1e-12)
    np.testing.assert_allclose(euler_yxz(m, 1), [30, 0, 0], atol=1e-9)


def test_relative_rotation_equals_global_formula(tmp_path):
    """R_chest_global^-1 R_head_global from forward kinematics equals the chain product."""
    rng = np.random.default_rng(1)
    rows = [frame(hips=rng.uniform(-60, 60, 3), spine=rng.uniform(-60, 60, 3),
                  neck=rng.uniform(-30, 30, 3), head=rng.uniform(-30, 30, 3)) for _ in range(5)]
    p = write(tmp_path, rig(frames=rows))
    s = parse_bvh(p)
    R_chest, _ = s.global_transform(s.index("Spine"))
    R_head, _ = s.global_transform(s.index("Head"))
    want = np.linalg.inv(R_chest) @ R_head
    got = read_bvh_head_motion(p).rotations()
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_bvh_to_avatar_conjugates(tmp_path):
    p = write(tmp_path, rig(frames=[frame(head=(0, 20, 30))]))  # pitch 20 then yaw 30 (Z X Y)
    plain = read_bvh_head_motion(p)
    flipped = read_bvh_head_motion(p, bvh_to_avatar=Rotation.from_euler("y", 180, degrees=True).as_matrix())
    # A character facing -z seen from the avatar's +z frame: yaw keeps its sign, pitch flips.
    R0 = Rotation.from_rotvec(plain.rotvecs[0]).as_matrix()
    M = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    np.testing.assert_allclose(flipped.rotations()[0], M @ R0 @ M.T, atol=1e-12)
    with pytest.raises(BvhError, match="t.bvh"):
        read_bvh_head_motion(p, bvh_to_avatar=np.diag([1.0, 1.0, -1.0]))


def test_root_motion(tmp_path):
    rows = [frame(hips_pos=(0, 100, 0)), frame(hips_pos=(10, 100, -5), spine=(0, 0, 90))]
    p = write(tmp_path, rig(frames=rows))
    np.testing.assert_allclose(read_bvh_head_motion(p).translations, 0)
    m = read_bvh_head_motion(p, root_motion=True)
    np.testing.assert_allclose(m.translations[0], 0, atol=1e-12)
    # Hips moved (10, 0, -5) cm; the spine's yaw of 90 swings the neck (offset (0, 25, 2)) about y:
    # its z offset 2 goes to x +2 and z -2.
    np.testing.assert_allclose(m.translations[1], [0.12, 0, -0.07], atol=1e-12)


def test_head_joint_detection(tmp_path):
    for name in ["mixamorig:Head", "head", "HEAD", "Character1_Head", "rig|Head"]:
        s = parse_bvh(write(tmp_path, rig(head=name)))
        assert s.joints[find_head_joint(s)].name == name
    # A joint literally called HeadTop_End is not the head.
    p = write(tmp_path, rig(head="HeadTop_End"))
    with pytest.raises(BvhError, match=r"t\.bvh.*no head joint.*'Hips'.*HeadTop_End"):
        read_bvh_head_motion(p)
    # An explicit joint name works, as does the short name behind a namespace.
    m = read_bvh_head_motion(p, joint="HeadTop_End")
    assert len(m) == 1
    p2 = write(tmp_path, rig(head="mixamorig:Head", frames=[frame(head=(0, 0, 30))]), "ns.bvh")
    assert euler_yxz(read_bvh_head_motion(p2, joint="head"))[0] == pytest.approx(30)
    with pytest.raises(BvhError, match=r"ns\.bvh.*no joint named 'Skull'"):
        read_bvh_head_motion(p2, joint="Skull")


def test_multiple_neck_joints_cmu_style(tmp_path):
    text = rig(neck="Neck").replace(
        "      JOINT Head\n", "      JOINT Neck1\n      {\n      OFFSET 0 5 0\n      CHANNELS 3 Zrotation Xrotation Yrotation\n      JOINT Head\n"
    ).replace("        }\n      }\n    }", "        }\n      }\n      }\n    }")
    text = text.rsplit("Frames:", 1)[0] + "Frames: 1\nFrame Time: 0.0333333\n" + " ".join(
        map(str, [0, 100, 0, 0, 0, 0, 0, 0, 0, 0, 5, 0, 0, 10, 0, 0, 15, 0])) + "\n"
    s = parse_bvh(write(tmp_path, text))
    assert s.names == ["Hips", "Spine", "Neck", "Neck1", "Head"]
    m = read_bvh_head_motion(s.path)
    np.testing.assert_allclose(m.rotvecs[0], [np.deg2rad(30), 0, 0], atol=1e-12)


# ----------------------------------------------------------------------------------------- resampling, writing
def test_resample_30_to_60_keeps_duration(tmp_path):
    rows = [frame(head=(0, 0, 3 * i)) for i in range(31)]  # 1 s at 30 fps, yaw 0..90
    p = write(tmp_path, rig(frames=rows))
    m30 = read_bvh_head_motion(p)
    m60 = read_bvh_head_motion(p, fps=60)
    assert m30.fps == 30 and m60.fps == 60
    assert len(m60) == 61 and m60.duration == pytest.approx(m30.duration) == pytest.approx(1.0)
    assert euler_yxz(m60, 1)[0] == pytest.approx(1.5, abs=1e-6)  # slerp half-way between frames
    assert euler_yxz(m60, 60)[0] == pytest.approx(90, abs=1e-6)


def test_write_read_round_trip(tmp_path):
    src = random_motion(frames=40, fps=25.0, seed=3)
    tr = np.cumsum(np.random.default_rng(0).normal(0, 0.01, (40, 3)), 0)
    src = HeadMotion(src.rotvecs, tr - tr[0], src.pivot, src.fps)
    out = tmp_path / "sub" / "rt.bvh"
    write_bvh_head_motion(out, src)
    assert sorted(x.name for x in out.parent.iterdir()) == ["rt.bvh"]  # no temporary left behind
    s = parse_bvh(out)
    assert s.names == ["Hips", "Spine", "Neck", "Head"] and s.joints[3].end_site is not None
    assert s.joints[3].channels == ("Zrotation", "Xrotation", "Yrotation")
    back = read_bvh_head_motion(out, root_motion=True)
    assert len(back) == len(src) and back.fps == 25.0
    err = (Rotation.from_rotvec(back.rotvecs).inv() * Rotation.from_rotvec(src.rotvecs)).magnitude()
    assert err.max() < 1e-6
    np.testing.assert_allclose(back.translations, src.translations, atol=1e-7)
    # Neck sits at the pivot in the written rig.
    _, p_neck = s.global_transform(s.index("Neck"))
    np.testing.assert_allclose(p_neck[0] * 0.01 - src.translations[0], src.pivot, atol=1e-7)


def test_write_round_trip_large_angles(tmp_path):
    eul = [[170, 0, 0], [0, 89.9999, 0], [0, -90, 0], [-120, 45, 60], [0, 0, 179]]
    src = HeadMotion(Rotation.from_euler("YXZ", eul, degrees=True).as_rotvec(), None, DEFAULT_PIVOT, 30)
    p = tmp_path / "big.bvh"
    write_bvh_head_motion(p, src)
    back = read_bvh_head_motion(p)
    err = (Rotation.from_rotvec(back.rotvecs).inv() * Rotation.from_rotvec(src.rotvecs)).magnitude()
    assert err.max() < 1e-6
    assert np.allclose(back[3].rotation, HeadPose.from_euler(-120, 45, 60).rotation, atol=1e-6)


# ----------------------------------------------------------------------------------------- the real file
@pytest.mark.skipif(not MIXAMO.exists(), reason=f"shared test data not found at {MIXAMO} (../shared/data)")
def test_real_mixamo_file():
    s = parse_bvh(MIXAMO)
    assert s.frames == 69 and s.fps == 30.0 and len(s.joints) == 55
    assert s.motion.shape == (69, 6 + 3 * 54)
    head = find_head_joint(s)
    assert s.joints[head].name == "mixamorig:Head"
    assert s.joints[s.joints[head].parent].name == "mixamorig:Neck"
    m = read_bvh_head_motion(MIXAMO)
    assert len(m) == 69 and m.fps == 30.0
    assert np.isfinite(m.rotvecs).all()
    ang = np.degrees(np.linalg.norm(m.rotvecs, axis=1))
    assert ang.max() < 120 and ang.max() > 1  # it moves, within human range
    # Independent check: Neck and Head locals in the file's Z Y X order, through scipy.
    cols = [s.joints[s.index("mixamorig:Neck")].channel_start, s.joints[head].channel_start]
    want = (Rotation.from_euler("ZYX", s.motion[:, cols[0]:cols[0] + 3], degrees=True)
            * Rotation.from_euler("ZYX", s.motion[:, cols[1]:cols[1] + 3], degrees=True))
    assert ((Rotation.from_rotvec(m.rotvecs).inv() * want).magnitude() < 1e-10).all()
    # Relative to the chest: equal to FK of the whole rig, R_spine2^-1 R_head.
    R_chest, _ = s.global_transform(s.index("mixamorig:Spine2"))
    R_head, _ = s.global_transform(head)
    np.testing.assert_allclose(m.rotations(), np.linalg.inv(R_chest) @ R_head, atol=1e-10)
    m60 = read_bvh_head_motion(MIXAMO, fps=60)
    assert m60.duration == pytest.approx(m.duration) and len(m60) == 137
    mr = read_bvh_head_motion(MIXAMO, root_motion=True)
    assert np.isfinite(mr.translations).all() and np.abs(mr.translations).max() < 2.0  # metres


# ----------------------------------------------------------------------------------------- bad inputs
GOOD = rig(frames=[frame(), frame()])

BAD = {
    "empty": ("", "empty file"),
    "not_bvh": ("ply\nformat ascii 1.0\n", "not a BVH file"),
    "no_root": ("HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.1\n1\n", "no ROOT"),
    "unclosed_brace": (GOOD.replace("        }\n      }\n    }\n  }\n}\n", "        }\n      }\n    }\n  }\n"),
                       r":25: unbalanced braces.*MOTION reached, expected '\}' closing joint 'Hips' \(opened at line 2\)"),
    "extra_brace": (GOOD.replace("}\nMOTION", "}\n}\nMOTION"), r":\d+: unbalanced braces"),
    "missing_open": (GOOD.replace("JOINT Spine\n  {", "JOINT Spine"), r"expected '\{' after joint 'Spine'"),
    "joint_without_name": (GOOD.replace("JOINT Spine", "JOINT"), "JOINT without a name"),
    "missing_offset": (GOOD.replace("    OFFSET 0 20 0\n", ""), "no OFFSET"),
    "bad_offset": (GOOD.replace("OFFSET 0 20 0", "OFFSET 0 x 0"), r":8: expected a number"),
    "nan_offset": (GOOD.replace("OFFSET 0 20 0", "OFFSET 0 nan 0"), "not finite"),
    "channel_count": (GOOD.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT",
                                   "CHANNELS 4 Zrotation Xrotation Yrotation\n    JOINT"), "unknown channel 'JOINT'"),
    "unknown_channel": (GOOD.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT",
                                     "CHANNELS 3 Zrotation Wrotation Yrotation\n    JOINT"), "unknown channel 'Wrotation'"),
    "channels_in_end_site": (GOOD.replace("OFFSET 0 15 0", "OFFSET 0 15 0\n CHANNELS 1 Xrotation"),
                             "in End Site"),
    "stray_token": (GOOD.replace("JOINT Spine", "BONE Spine"), "unexpected 'BONE'"),
    "no_motion": (GOOD.split("MOTION")[0], "no MOTION section"),
    "no_frames": (GOOD.replace("Frames: 2\n", ""), "expected 'Frames: N'"),
    "frames_not_int": (GOOD.replace("Frames: 2", "Frames: 2.5"), "non-negative integer"),
    "frames_negative": (GOOD.replace("Frames: 2", "Frames: -2"), "non-negative integer"),
    "no_frame_time": (GOOD.replace("Frame Time: 0.03333333\n", ""), "expected 'Frame Time"),
    "frame_time_zero": (GOOD.replace("Frame Time: 0.03333333", "Frame Time: 0"), "must be a positive"),
    "frame_time_negative": (GOOD.replace("Frame Time: 0.03333333", "Frame Time: -0.1"), "must be a positive"),
    "frame_time_nan": (GOOD.replace("Frame Time: 0.03333333", "Frame Time: nan"), "must be a positive"),
    "frame_time_text": (GOOD.replace("Frame Time: 0.03333333", "Frame Time: fast"), "not a number"),
    "truncated_frames": (GOOD.replace("Frames: 2", "Frames: 3"), "truncated: 'Frames: 3' but the file holds only 2"),
    "truncated_line": (GOOD.rstrip("\n").rsplit(" ", 3)[0] + "\n", r":30: truncated frame: 12 values"),
    "long_line": (GOOD.rstrip("\n") + " 7\n", r":30: too many values: 16"),
    "non_numeric": (GOOD.rstrip("\n").rsplit(" ", 1)[0] + " abc\n", r":30: non-numeric value 'abc' \(column 15: Head.Yrotation\)"),
    "nan_value": (GOOD.rstrip("\n").rsplit(" ", 1)[0] + " nan\n", r":30: non-finite value nan"),
    "inf_value": (GOOD.replace("\n0 100 0", "\n0 inf 0", 1), r":29: non-finite value inf \(column 2: Hips.Yposition\)"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_the_file(tmp_path, case):
    text, pattern = BAD[case]
    p = write(tmp_path, text, f"bad_{case}.bvh")
    with pytest.raises(BvhError, match=rf"bad_{case}\.bvh.*{pattern}"):
        read_bvh_head_motion(p)


def test_good_template_is_good(tmp_path):
    assert len(read_bvh_head_motion(write(tmp_path, GOOD))) == 2


def test_absurd_frame_count_fails_fast(tmp_path):
    p = write(tmp_path, GOOD.replace("Frames: 2", f"Frames: {10**12}"))
    t0 = time.perf_counter()
    with pytest.raises(BvhError, match=r"\.bvh:\d+: truncated: 'Frames: 1000000000000'"):
        parse_bvh(p)
    assert time.perf_counter() - t0 < 1.0


def test_binary_and_missing_files(tmp_path):
    b = tmp_path / "bin.bvh"
    b.write_bytes(b"HIERARCHY\x00\x01\x02" * 10)
    with pytest.raises(BvhError, match=r"bin\.bvh: binary data"):
        parse_bvh(b)
    with pytest.raises(BvhError, match=r"nope\.bvh: cannot read"):
        parse_bvh(tmp_path / "nope.bvh")


def test_extra_frames_warn_and_are_ignored(tmp_path):
    p = write(tmp_path, GOOD.replace("Frames: 2", "Frames: 1"))
    with pytest.warns(BvhWarning, match=r"t\.bvh:30: 'Frames: 1' but 2 frame lines"):
        s = parse_bvh(p)
    assert s.frames == 1 and s.motion.shape == (1, 15)


def test_zero_frames(tmp_path):
    p = write(tmp_path, GOOD.split("Frames:")[0] + "Frames: 0\nFrame Time: 0.04\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = parse_bvh(p)
    assert s.frames == 0 and s.motion.shape == (0, 15) and s.fps == 25.0
    with pytest.raises(BvhError, match=r"t\.bvh: 'Frames: 0'"):
        read_bvh_head_motion(p)


# ----------------------------------------------------------------------------------------- units
def scaled_rig(metres_per_unit: float, frames) -> str:
    """The test rig (built in centimetres) rewritten in another unit: offsets and root positions
    divided by ``metres_per_unit / 0.01``."""
    k = 0.01 / metres_per_unit
    text = rig(frames=[[v * k if i < 3 else v for i, v in enumerate(row)] for row in frames])
    out = []
    for line in text.split("\n"):
        if line.strip().startswith("OFFSET"):
            nums = [float(v) * k for v in line.split()[1:]]
            line = line[:line.index("OFFSET")] + "OFFSET " + " ".join(f"{v:.9g}" for v in nums)
        out.append(line)
    return "\n".join(out)


@pytest.mark.parametrize("unit,name", [(0.01, "centimetres"), (1.0, "metres"), (0.001, "millimetres"),
                                       (0.0254, "inches"), (0.0254 / 0.45, "CMU units (1/0.45 inch)")])
def test_root_motion_units_from_the_skeleton(tmp_path, unit, name):
    """The rig is 70 cm from hips to crown; written in each unit, the estimate finds the unit and
    the root travel comes out the same in metres (the hips move 10 cm in x, 5 cm back in z)."""
    from dgh_avatar.adapters.bvh import bvh_units

    rows = [frame(hips_pos=(0, 100, 0)), frame(hips_pos=(10, 100, -5))]
    p = write(tmp_path, scaled_rig(unit, rows))
    u = bvh_units(p)
    assert u.plausible and u.how == name and u.metres_per_unit == pytest.approx(unit)
    assert u.torso_metres == pytest.approx(np.hypot(0.70, 0.03), abs=1e-6)  # offsets sum to (0, 70, 3) cm
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a plausible unit warns about nothing
        m = read_bvh_head_motion(p, root_motion=True)
    np.testing.assert_allclose(m.translations[1], [0.10, 0.0, -0.05], atol=1e-6)


def test_root_motion_units_implausible_warns(tmp_path):
    """A skeleton 3 units from hips to crown fits no unit (3 cm, 3 m, 7.6 cm in inches, 17 cm in CMU
    units, 30 cm in decimetres): a warning naming the file and the flag, and the travel scaled to a
    0.72 m torso; an explicit unit_scale is taken as given."""
    rows = [frame(hips_pos=(0, 100, 0)), frame(hips_pos=(10, 100, 0))]
    p = write(tmp_path, scaled_rig(0.7 / 3, rows))  # 70 cm -> 3 units
    from dgh_avatar.adapters.bvh import BvhWarning, bvh_units

    u = bvh_units(p)
    assert not u.plausible and "implausible" in u.how
    with pytest.warns(BvhWarning, match=r"t\.bvh.*unit_scale"):
        m = read_bvh_head_motion(p, root_motion=True)
    assert np.linalg.norm(m.translations[1]) == pytest.approx(0.10 * 0.72 / np.hypot(0.70, 0.03), rel=1e-5)
    m2 = read_bvh_head_motion(p, root_motion=True, unit_scale=0.5)
    assert m2.translations[1][0] == pytest.approx(0.5 * 0.10 / (0.7 / 3), rel=1e-5)
    with pytest.raises(BvhError, match="unit_scale"):
        read_bvh_head_motion(p, root_motion=True, unit_scale=-1.0)


def test_mixamo_units_are_centimetres():
    if not MIXAMO.is_file():
        pytest.skip(f"shared test data not found: {MIXAMO} (../shared/data)")
    from dgh_avatar.adapters.bvh import bvh_units

    u = bvh_units(MIXAMO)
    assert u.plausible and u.how == "centimetres" and 0.6 < u.torso_metres < 0.9


def test_cli_from_bvh_reports_estimated_units(tmp_path, capsys):
    import json

    from dgh_avatar.cli import main

    rows = [frame(hips_pos=(0, 100, 0)), frame(hips_pos=(10, 100, -5))]
    p = write(tmp_path, scaled_rig(0.0254 / 0.45, rows))  # CMU units
    js = tmp_path / "m.json"
    assert main(["motion", "from-bvh", str(p), "--out", str(tmp_path / "m.npz"), "--root-motion", "--json", str(js)]) == 0
    assert "CMU units" in capsys.readouterr().out
    info = json.loads(js.read_text())
    assert info["units"]["how"] == "CMU units (1/0.45 inch)" and info["units"]["estimated"] is True
    assert info["max_translation_m"] == pytest.approx(np.hypot(0.10, 0.05), rel=1e-5)
    assert main(["motion", "from-bvh", str(p), "--out", str(tmp_path / "m.npz"), "--root-motion", "--unit-scale", "0.01",
                 "--json", str(js)]) == 0
    assert json.loads(js.read_text())["units"] == {"metres_per_unit": 0.01, "estimated": False}
