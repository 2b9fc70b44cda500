"""The file's KK tool frame against xyz/rpy tool frames, for pose data.

    .venv/bin/python benchmarks/xyzrpy_tool.py [--json FILE]

A KK tool frame on the last joint's axis (alpha = 0: the usual flange tool) cannot tilt about
y_n, nor (with d = 0) move along y_n, so a real tool a few milliradians off cannot be fitted
from poses; `calibrate` also fits the tools as xyz/rpy frames and keeps them where the data
need them (README, "automatic xyz/rpy tools"). Each case is calibrated in the file's form
(``regular_tools=False``) and as `calibrate` does by default, and judged on 40 configurations
it was not fitted to (position and orientation error against the real robot's poses):

* the bundled PUMA 560 (tool d7 = 5 cm) and RX-90 (tool on the flange axis), 0.5 mm /
  0.5 mrad off nominal, the tool also tilted 3 mrad about y_n and 2 mm off along y_n; 60 poses
  with 10 um / 10 urad noise (the data of `tests/test_xyzrpy_tool.py` for the PUMA);
* the same robots without the tilt and offset (a tool the file's form represents), where the
  file's form must be kept.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import jaxcal
from jaxcal._robot import with_xyzrpy_tools
from jaxcal._simulate import ErrorScale, perturb
from jaxcal._so3 import log_so3


def _poses(robot, q) -> np.ndarray:
    rotation, position = (np.asarray(a) for a in jaxcal.tool_frame(robot, q))
    return np.concatenate([position, np.asarray(log_so3(rotation))], axis=1)


def _errors(robot, real, q) -> tuple[float, float]:
    """Mean position (m) and orientation (rad) error of ``robot`` against ``real`` at q."""
    r1, p1 = (np.asarray(a) for a in jaxcal.tool_frame(robot, q))
    r2, p2 = (np.asarray(a) for a in jaxcal.tool_frame(real, q))
    relative = np.einsum("kji,kjl->kil", r1, r2)
    angle = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    return float(np.linalg.norm(p1 - p2, axis=1).mean()), float(angle.mean())


def case(name: str, tilted: bool) -> dict:
    robot = jaxcal.load_robot(jaxcal.bundled_robot_path(name))
    rng = np.random.default_rng(4)
    real = with_xyzrpy_tools(perturb(robot, ErrorScale(5e-4, 5e-4), rng))
    if tilted:
        params = np.asarray(real.params).copy()
        index = real.structure.index
        params[index[f"pitch{robot.n_joints + 1}"]] += 0.003
        params[index[f"y{robot.n_joints + 1}"]] += 0.002
        real = real.with_params(params)
    low, high = (np.asarray(b) for b in robot.joint_bounds())
    fit, held = rng.uniform(low, high, (60, 6)), rng.uniform(low, high, (40, 6))
    term = jaxcal.pose_term(robot, fit, _poses(real, fit) + rng.normal(0.0, 1e-5, (60, 6)))
    out = {"robot": name, "tool": "tilted and offset" if tilted else "KK-representable"}
    for label, regular in (("file", False), ("default", True)):
        start = time.perf_counter()
        result = jaxcal.calibrate(robot, term, regular_tools=regular)
        seconds = time.perf_counter() - start
        position, angle = _errors(result.robot, real, held)
        out[label] = {
            "status": result.status,
            "tool_form": result.tool_form,
            "rank": result.identifiability.rank,
            "rms": result.rms_after,
            "held_out_position_mm": 1e3 * position,
            "held_out_angle_mrad": 1e3 * angle,
            "seconds": seconds,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    jaxcal.configure_runtime(cpu_devices=1)
    rows = [case(name, tilted) for name in ("puma560", "rx90") for tilted in (True, False)]
    for row in rows:
        print(f"{row['robot']}, tool {row['tool']}:")
        for label in ("file", "default"):
            r = row[label]
            print(
                f"  {label:8s} {r['status']:10s} tool {r['tool_form']:7s} rank {r['rank']}  "
                f"held-out mean {r['held_out_position_mm']:.4f} mm, "
                f"{r['held_out_angle_mrad']:.4f} mrad  ({r['seconds']:.1f} s)"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
