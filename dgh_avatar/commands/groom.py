"""``dgh groom make|convert|info``: procedural grooms; convert and inspect strand files."""
from __future__ import annotations

import sys

from ._args import add_common, positive_int


def register(sub) -> None:
    g = sub.add_parser("groom", help="procedural grooms; convert and inspect strand files")
    gs = g.add_subparsers(dest="sub", metavar="SUBCOMMAND")
    gm = add_common(gs.add_parser("make", help="write a procedural toy groom"))
    gm.add_argument("--style", default="straight", help="straight, short, wavy, curly or ponytail (default straight)")
    gm.add_argument("--strands", type=positive_int, default=300, help="number of strands (default 300)")
    gm.add_argument("--vertices", type=positive_int, default=24, help="vertices per strand (default 24)")
    gm.add_argument("--length", type=float, default=None, help="strand length in metres (default: the style's)")
    gm.add_argument("--out", required=True, help=".npz .hair .data .bin .ply or .usda")
    gm.set_defaults(func=run_make, announce=True)  # announce: cli.main prints a stage line before torch loads
    gc = add_common(gs.add_parser("convert", help="convert between strand formats (by extension)"))
    gc.add_argument("input", help="strand file to read: .hair .data .bin .ply (strand PLY) .npz .usd(a/c) .abc")
    gc.add_argument("output", help="strand file to write, format by extension: .hair .data .bin .ply .npz .usda .abc")
    gc.add_argument("--scale", type=float, default=1.0, help="multiply positions (0.001: mm -> m; default 1)")
    gc.add_argument("--up", default=None, help="the input's up axis: +x -x +y -y +z -z, turned to +y (default +y: unchanged)")
    gc.add_argument("--resample", type=int, default=None, help="resample to N vertices per strand (default: keep the file's)")
    gc.add_argument("--abc-units", default="cm", choices=("cm", "m", "mm"),
                    help="units of an .abc output (default cm: Unreal's groom import, 1 unit = 1 cm; the file "
                         "records them, and an .abc input is always read back to metres)")
    gc.add_argument("--abc-up", default="Y", choices=("Y", "Z"),
                    help="up axis of an .abc output (default Y: Unreal's default groom import; Z: Blender's)")
    gc.set_defaults(func=run_convert, announce=True)
    gi = add_common(gs.add_parser("info", help="statistics of a strand file"), json_out=True)
    gi.add_argument("input", help="strand file (.hair .data .bin .ply .npz ...)")
    gi.set_defaults(func=run_info)


def announce_groom_write(command: str, out: str, g, write) -> None:
    """Say what writing groom ``g`` to ``out`` will take: ``write(path, groom)`` of its first 20 and
    80 strands into a temporary folder, measured, extrapolated to all strands (format overheads fitted)."""
    from pathlib import Path

    import numpy as np

    from ..announce import announce, sample_cost
    from ..progress import Stage

    S = g.num_strands
    suffix = Path(out).suffix or ".npz"
    with Stage(command, f"writing 20 + 80 sample strands as {suffix} to measure the cost of one"):
        cost = sample_cost(lambda p, n: write(p, g.select(np.arange(n))), suffix, S, 20, 80)
    announce(command, out, cost.nbytes, detail=f"{S:,} strands, {g.num_points:,} points, "
             f"{cost.bytes_per_unit:,.0f} bytes a strand, from sample files", units=S, unit="strand",
             unit_seconds=cost.seconds_per_unit, measured="from the samples")


def run_make(a) -> int:
    from ..progress import Stage

    with Stage("dgh groom make", "loading the groom tools"):
        from ..adapters.strands import write_strands
        from ..toy import make_groom

    with Stage("dgh groom make", f"growing {a.strands:,} {a.style} strands"):
        g = make_groom(a.style, num_strands=a.strands, num_vertices=a.vertices, length=a.length, seed=a.seed)
    announce_groom_write("dgh groom make", a.out, g, write_strands)
    write_strands(a.out, g)
    print(f"wrote {a.out}: {g.num_strands} strands x {a.vertices} vertices ({a.style})")
    return 0


def run_convert(a) -> int:
    from ..progress import Stage

    with Stage("dgh groom convert", "loading the strand readers and writers"):
        import numpy as np

        from ..adapters.strands import read_strands_with_info, write_strands
        from ..groom import DEFAULT_THICKNESS

    with Stage("dgh groom convert", f"reading {a.input}"):
        g, info = read_strands_with_info(a.input, scale=a.scale, up=a.up)
    if a.resample:
        g = g.resample(a.resample)
    lo, hi = g.bounds()
    size = float(np.linalg.norm(hi - lo))
    if not 0.02 <= size <= 5.0:  # a head of hair spans about 0.2-1 m
        print(f"dgh groom: warning: {a.input}: the groom spans {size:.4g} units after --scale {a.scale:g}; the project "
              "works in metres (a millimetre file needs --scale 0.001, centimetres --scale 0.01)", file=sys.stderr)
    defaults = {"colours": "brown", "thickness": f"a diameter of {DEFAULT_THICKNESS:g} m"}
    missing = [k for k, has in (("colours", info["has_colors"]), ("thickness", info["has_thickness"])) if not has]
    if missing:
        print(f"dgh groom: note: {a.input} stores no {' or '.join(missing)}; {a.output} gets the defaults "
              f"({', '.join(defaults[k] for k in missing)})", file=sys.stderr)
    if str(a.output).lower().endswith(".abc"):  # Unreal's groom Alembic: units and axes by the options above
        from ..adapters.alembic import AlembicUnavailable, write_groom_abc

        try:
            announce_groom_write("dgh groom convert", a.output, g,
                                 lambda p, gg: write_groom_abc(p, gg, units=a.abc_units, up=a.abc_up))
            write_groom_abc(a.output, g, units=a.abc_units, up=a.abc_up)
        except AlembicUnavailable as e:
            print(f"dgh groom: error: {e}", file=sys.stderr)
            return 1
        print(f"wrote {a.output}: {g.num_strands} strands, {g.num_points} points (Alembic groom, {a.abc_units}, "
              f"{a.abc_up} up)")
        return 0
    announce_groom_write("dgh groom convert", a.output, g, write_strands)
    write_strands(a.output, g)
    print(f"wrote {a.output}: {g.num_strands} strands, {g.num_points} points")
    return 0


def run_info(a) -> int:
    import json

    from ..adapters.strands import strands_info
    from ..io_utils import json_default, write_json

    info = strands_info(a.input)
    print(json.dumps(info, indent=2, default=json_default))
    write_json(a.json, info)
    return 0
