"""Errors that name the parameter to change: Python spelling in the API, the options' spelling on the
command line (dgh_avatar.errors.DGHError.naming / message_for; commands/_inputs.AVATAR_OPTIONS), with
no rewording of the text by the command."""
from __future__ import annotations

import numpy as np
import pytest

from dgh_avatar.adapters.avatar import AvatarError, find_head_pivot
from dgh_avatar.adapters.avatar_frames import check_cloud
from dgh_avatar.adapters.ply import PlyError, read_ply, write_ply
from dgh_avatar.commands._inputs import AVATAR_OPTIONS
from dgh_avatar.errors import DGHError
from dgh_avatar.gaussians import GaussianCloud


def _cloud(points: np.ndarray) -> GaussianCloud:
    n = len(points)
    return GaussianCloud.from_activated(points, np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), 0.01),
                                        np.full(n, 0.9), colors=np.full((n, 3), 0.5))


def test_naming_known_answer():
    class E(ValueError, DGHError):
        pass

    e = E.naming("a.ply: no neck", "check {up}/{front} or pass {pivot}", up="up", front="front", pivot="pivot=(x, y, z)")
    assert isinstance(e, E) and isinstance(e, ValueError)
    assert str(e) == "a.ply: no neck; check up/front or pass pivot=(x, y, z)"
    assert e.params == {"up": "up", "front": "front", "pivot": "pivot=(x, y, z)"}
    assert e.message_for({"up": "--up", "front": "--front", "pivot": "--pivot=X,Y,Z"}) == \
        "a.ply: no neck; check --up/--front or pass --pivot=X,Y,Z"
    assert e.message_for({"pivot": "--pivot=X,Y,Z"}) == "a.ply: no neck; check up/front or pass --pivot=X,Y,Z"
    assert E("plain").message_for(AVATAR_OPTIONS) == "plain"  # an error that names no parameter


def test_nonfinite_ply_names_drop_nonfinite(tmp_path):
    pts = np.random.default_rng(0).normal(size=(20, 3))
    pts[4, 1] = np.nan
    p = tmp_path / "nan.ply"
    write_ply(p, _cloud(pts))
    with pytest.raises(PlyError) as ei:
        read_ply(p)
    e = ei.value
    assert str(e) == f"{p}: 1 of 20 Gaussians have NaN/Inf values (rows 4); pass drop_nonfinite=True to drop them"
    assert e.message_for(AVATAR_OPTIONS) == f"{p}: 1 of 20 Gaussians have NaN/Inf values (rows 4); pass --drop-nonfinite to drop them"
    with pytest.raises(AvatarError) as ei:
        check_cloud(_cloud(pts))
    assert str(ei.value).endswith("drop them first (read_ply(..., drop_nonfinite=True))")
    assert ei.value.message_for(AVATAR_OPTIONS).endswith("drop them first (--drop-nonfinite)")


def test_no_neck_names_up_front_and_pivot():
    ball = np.random.default_rng(1).normal(size=(3000, 3))
    ball /= np.linalg.norm(ball, axis=1, keepdims=True)  # a sphere: no head on a neck on shoulders
    with pytest.raises(AvatarError) as ei:
        find_head_pivot(_cloud(ball * 0.3))
    e = ei.value
    assert str(e).startswith("find_head_pivot: no head on a neck on shoulders")
    assert str(e).endswith("; check up/front or pass pivot=(x, y, z)")
    assert e.message_for(AVATAR_OPTIONS).endswith("; check --up/--front or pass --pivot=X,Y,Z")
    assert e.message_for(AVATAR_OPTIONS).startswith(e.problem)  # the problem's text is not touched
