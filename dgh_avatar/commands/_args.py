"""Argument helpers shared by the ``dgh`` command groups: value types and the options every
command has.

The value types raise ``argparse.ArgumentTypeError``, so a bad value stops the command before any
work with argparse's own one-line usage error that names the option, e.g.
``dgh train coarse: error: argument --save-every: must be an integer >= 1, got '0'``.

Nothing here imports more than the standard library: ``dgh --help`` builds every parser.
"""
from __future__ import annotations

import argparse
import math


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}")
        return v

    return parse


positive_int = _int_at_least(1)
nonnegative_int = _int_at_least(0)


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def triple(text: str) -> tuple[float, float, float]:
    """``x,y,z`` -> three floats (spaces allowed)."""
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers x,y,z, got {text!r}")
    return vals  # type: ignore[return-value]


def add_common(p: argparse.ArgumentParser, json_out: bool = False) -> argparse.ArgumentParser:
    """``--seed`` (and ``--json FILE`` for commands that report numbers)."""
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    if json_out:
        p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    return p


def add_run_options(p: argparse.ArgumentParser, json_out: bool = True) -> None:
    """The options of the long-running commands (``dgh train``, ``dgh eval``): ``--seed`` (>= 0),
    ``--json``, ``--threads``, ``--quiet``."""
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    if json_out:
        p.add_argument("--json", metavar="FILE", help="also write the reported numbers as JSON")
    p.add_argument("--threads", type=positive_int, default=None, help="torch / numba threads (default: all cores; torchrun sets 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_stage1_data_args(p) -> None:
    """``--data`` and its companions (``dgh train coarse|fine``, ``dgh eval deformation``)."""
    p.add_argument("--data", metavar="DIR", help="geometry dataset (`dgh dataset geometry`), or 'synthetic[:spring|xpbd]'")
    p.add_argument("--test-sequences", type=positive_int, default=2, help="held-out sequences of synthetic data (default 2)")
    p.add_argument("--limit-sequences", type=positive_int, default=None, help="use only the first N sequences of the split")
    p.add_argument("--style", default="straight", help="groom style of synthetic data (default straight)")


def print_help_and_fail(parser: argparse.ArgumentParser):
    """The handler of a group given without its subcommand (``dgh dataset``): its help, exit 2."""
    def run(a) -> int:
        parser.print_help()
        return 2

    return run


def add_sim_args(p: argparse.ArgumentParser) -> None:
    """XPBD overrides of :class:`dgh_avatar.sim.config.SimConfig` (``dgh simulate``, ``dgh dataset geometry``)."""
    g = p.add_argument_group("simulation (defaults: SimConfig)")
    g.add_argument("--substeps", type=int, default=None, help="XPBD substeps per frame (default 16)")
    g.add_argument("--bend-stiffness", type=float, default=None, help="EI / rho in m^4/s^2 (default 2e-3)")
    g.add_argument("--damping", type=float, default=None, help="air drag 1/s (default 1.2)")
    g.add_argument("--friction", type=float, default=None, help="hair-body friction coefficient (default 0.3)")


def _or_preset(value) -> str:
    return "the preset's" if value is None else str(value)


def add_groom_args(p: argparse.ArgumentParser, strands: int | None, vertices: int | None) -> None:
    """The groom and body a simulation runs on (``dgh simulate``, ``dgh dataset geometry``)."""
    p.add_argument("--groom", default=None, help="strand file (.npz .hair .data .bin .ply); default: a toy groom")
    p.add_argument("--groom-scale", type=float, default=1.0, help="unit scale of the strand file (0.001: mm -> m; default 1: metres)")
    p.add_argument("--style", default="straight", help="toy groom style: straight, short, wavy, curly, ponytail (default straight)")
    p.add_argument("--strands", type=positive_int, default=strands, help=f"strands (toy groom; a file is subsampled to at most this; default {_or_preset(strands)})")
    p.add_argument("--vertices", type=positive_int, default=vertices, help=f"vertices per strand (resampled; default {_or_preset(vertices)})")
    p.add_argument("--body", default=None, help="body npz (BodyModel.save); default: the toy body")
