"""Convert a groom between strand formats, fixing units and axes on the way.

    python examples/convert_groom.py ../shared/data/hair_ct2hair_bangs_100.data /tmp/bangs.hair --scale 0.001 --up +x

The CT2Hair example groom is in millimetres with its strands running along -x, so ``--scale
0.001 --up +x`` gives metres, hanging along -y as dgh-avatar's frame expects.

Time: about 10 s for the 100-strand example (3 CPU-seconds; session 30, 2 cores at load average 13),
nearly all of it importing torch and dgh_avatar; ``dgh groom convert`` does the same and says the
output's size first.
"""
import argparse

print("loading dgh_avatar ...", flush=True)  # the import below takes seconds on a busy machine

from dgh_avatar.adapters import read_strands, strands_info, write_strands  # noqa: E402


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
    print(f"writing {groom.num_strands:,} strands ({groom.num_points:,} points) to {a.output} ...", flush=True)
    write_strands(a.output, groom)
    info = strands_info(a.output)
    print(f"{a.output}: {info['strands']} strands, {info['points']} points, mean length {info['mean_length']:.4f}")


if __name__ == "__main__":
    main()
