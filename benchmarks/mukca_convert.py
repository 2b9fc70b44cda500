"""Convert MUKCa recordings (hole_0.csv / hole_1.csv per tool position) to jaxcal point files.

    .venv/bin/python benchmarks/mukca_convert.py SOURCE/data/panda_7 OUT/panda-mukca/panda_7

MUKCa (platonics-delft/kinematics_calibration, MIT) records, for each position of its
two-socket tool, the joint readings of every seating in ``hole_0.csv`` and ``hole_1.csv``
(seven comma-separated radians a row). Each position with both files becomes
``OUT/<position>.csv``, method ``point``: point 0 = hole_0, point 1 = hole_1, rows in file
order. Positions missing a file are listed and skipped. Nothing is written over: an existing
output file is an error. `benchmarks/real_data.py --realdata` reads the result beside a
``panda_ball.toml``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

N_JOINTS = 7


def convert_position(folder: Path) -> str:
    """The jaxcal point file of one MUKCa position folder, as text."""
    lines = [
        f"# MUKCa {folder.parent.name}/{folder.name}: ball centre in socket 0 (point 0) or "
        "socket 1 (point 1)",
        "# q rad (Franka joint_states); every row of hole_0.csv then hole_1.csv, as recorded",
        ",".join([f"q{j}" for j in range(1, N_JOINTS + 1)] + ["point"]),
    ]
    for point in (0, 1):
        path = folder / f"hole_{point}.csv"
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
        if rows.shape[1] != N_JOINTS or not np.all(np.isfinite(rows)):
            raise ValueError(f"{path}: expected rows of {N_JOINTS} finite joint readings")
        # The source's text as it is (no float round trip): the rows were parsed only to check.
        text = [line.strip() for line in path.read_text().splitlines() if line.strip()]
        lines += [f"{line},{point}" for line in text]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="a MUKCa robot folder (data/panda_N)")
    parser.add_argument("out", type=Path, help="the folder for the jaxcal point files")
    args = parser.parse_args(argv)
    positions = sorted(p for p in args.source.iterdir() if p.is_dir())
    args.out.mkdir(parents=True, exist_ok=True)
    for folder in positions:
        if not all((folder / f"hole_{k}.csv").is_file() for k in (0, 1)):
            print(f"skipped {folder.name}: hole_0.csv and hole_1.csv are not both there")
            continue
        target = args.out / f"{folder.name}.csv"
        if target.exists():
            print(f"error: {target} exists; choose another output folder", file=sys.stderr)
            return 2
        try:
            text = convert_position(folder)
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        partial = target.with_suffix(".csv.partial")
        partial.write_text(text)
        partial.replace(target)
        print(f"{target}: {text.count(chr(10)) - 3} configurations")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
