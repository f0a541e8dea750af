"""Convert a groom between strand formats, fixing units and axes on the way.

    python examples/convert_groom.py ../shared/data/hair_ct2hair_bangs_100.data /tmp/bangs.hair --scale 0.001 --up +x

The CT2Hair example groom is in millimetres with its strands running along -x, so ``--scale
0.001 --up +x`` gives metres, hanging along -y as dgh-avatar's frame expects.
"""
import argparse

from dgh_avatar.adapters import read_strands, strands_info, write_strands


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--up", default=None)
    ap.add_argument("--resample", type=int, default=None)
    a = ap.parse_args()
    groom = read_strands(a.input, scale=a.scale, up=a.up)
    if a.resample:
        groom = groom.resample(a.resample)
    write_strands(a.output, groom)
    info = strands_info(a.output)
    print(f"{a.output}: {info['strands']} strands, {info['points']} points, mean length {info['mean_length']:.4f}")


if __name__ == "__main__":
    main()
