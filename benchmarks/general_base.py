"""The general base against a singular KK base, for position data in a sensor's frame.

    .venv/bin/python benchmarks/general_base.py [--realdata ../shared/realdata] [--json FILE]

A KK base with joint 1's axis on z0 (alpha1 = beta1 = 0, d1 = 0) cannot move that axis
sideways, so a sensor frame registered off sideways is not representable; `calibrate`
identifies such a base as the general frame of the same transform (README, "automatic general
base"). Each case is calibrated both ways (``regular_base`` True / False) and judged on
configurations it was not fitted to:

* simulated: the bundled RX-90, its tracker frame 2 / 3 mm and 3 mrad off the file's base, the
  arm 0.5 mm / 0.5 mrad off nominal, 80 positions with 10 um noise; error against the real
  robot's points at 40 other configurations (the data of `tests/test_general_base.py`);
* simulated, known planes (method 1): the same kind of RX-90 touching four known planes in
  general position (60 touches each, probe noise 10 um), judged the same way; and on three of
  them, where the forms identify as much and `calibrate` keeps the file's form;
* simulated, a tracker's positions with touches of three unknown planes (one calibration
  of both data sets, `--add`): the planes take up the base for the touches, the positions
  still see its sideways registration;
* measured (with ``--realdata``): the IRB 120 point-1 file with its registration removed (base
  at identity, joint 1 on z0: 0.9 m from the tracker's origin), a quarter of the
  configurations held out (the calibration's own ``--holdout`` figure).
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import numpy as np

import jaxcal
from jaxcal._calibrate import general_base_sees_more
from jaxcal._robot import kk_base_lever, with_general_base
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data

# Four known planes in general position within the RX-90's reach (n . x = d).
KNOWN_PLANES = {
    0: ((0.1, 0.2, 1.0), 0.3),
    1: ((1.0, 0.3, 0.1), 0.5),
    2: ((-0.2, 1.0, 0.3), 0.45),
    3: ((0.7, 0.7, 0.5), 0.6),
}


def registered_off(rx90, rng) -> jaxcal.Robot:
    """The RX-90 0.5 mm / 0.5 mrad off nominal, its world frame 2 / 3 mm and 3 mrad off."""
    real = perturb(with_general_base(rx90), ErrorScale(5e-4, 5e-4), rng)
    params = np.asarray(real.params).copy()
    index = real.structure.index
    for name, offset in (
        ("base.x", 2e-3),
        ("base.y", 3e-3),
        ("base.yaw", 3e-3),
        ("base.roll", 1e-3),
    ):
        params[index[name]] += offset
    return real.with_params(params)


def tracker_positions(rx90, real, rng, n: int):
    """``n`` positions of ``real`` with 10 um noise as a term of ``rx90``, then 40
    configurations to hold out and the real robot's points there."""
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    fit, held = rng.uniform(low, high, (n, 6)), rng.uniform(low, high, (40, 6))
    measured = np.asarray(jaxcal.terminal_point(real, fit)) + rng.normal(0, 1e-5, (n, 3))
    truth = np.asarray(jaxcal.terminal_point(real, held))
    return jaxcal.position_term(rx90, fit, measured), held, truth


def simulated() -> dict:
    rx90 = jaxcal.load_robot(jaxcal.bundled_robot_path("rx90"))
    rng = np.random.default_rng(3)
    term, held, truth = tracker_positions(rx90, registered_off(rx90, rng), rng, 80)
    out = {"robot": "rx90 (simulated)", "kk_base_lever_m": kk_base_lever(rx90)}
    for label, regular in (("kk", False), ("general", True)):
        out[label] = figures(jaxcal.calibrate(rx90, term, regular_base=regular), held, truth)
    return out


def figures(result, held, truth) -> dict:
    """Status, rank, RMS and the error against the real robot's points ``truth`` at ``held``."""
    error = np.linalg.norm(np.asarray(jaxcal.terminal_point(result.robot, held)) - truth, axis=1)
    return {
        "status": result.status,
        "rank": result.identifiability.rank,
        "rms_mm": 1e3 * result.rms_after,
        "held_out_mean_mm": 1e3 * float(error.mean()),
        "held_out_max_mm": 1e3 * float(error.max()),
    }


def known_planes(n_planes: int) -> dict:
    rx90 = jaxcal.load_robot(jaxcal.bundled_robot_path("rx90"))
    rng = np.random.default_rng(3)
    real = registered_off(rx90, rng)
    planes = {
        k: (tuple(np.asarray(n) / np.linalg.norm(n)), d)
        for k, (n, d) in KNOWN_PLANES.items()
        if k < n_planes
    }
    data, used = simulate_data(
        real, rx90, "plane-known", 60 * n_planes, rng, Noise(sensor=1e-5), planes=planes
    )
    term = jaxcal.plane_term(rx90, data.joints, used, False, plane_ids=data.ids)
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    held = rng.uniform(low, high, (40, 6))
    truth = np.asarray(jaxcal.terminal_point(real, held))
    out = {
        "robot": f"rx90 (simulated), {n_planes} known planes",
        "kk_base_lever_m": kk_base_lever(rx90),
        "general_base_sees_more": general_base_sees_more(rx90, (term,)),
    }
    for label, regular in (("kk", False), ("general", True)):
        # On three planes `calibrate` keeps the file's form: the general form is forced here
        # (the robot given in it) to show what it would do.
        robot = with_general_base(rx90) if regular else rx90
        out[label] = figures(jaxcal.calibrate(robot, term, regular_base=False), held, truth)
    return out


def positions_with_touches() -> dict:
    """A tracker's 40 positions and 120 touches of three unknown planes (10 um noise each):
    the data sets of one arm calibrated at once (`--add`)."""
    rx90 = jaxcal.load_robot(jaxcal.bundled_robot_path("rx90"))
    rng = np.random.default_rng(3)
    real = registered_off(rx90, rng)
    positions, held, truth = tracker_positions(rx90, real, rng, 40)
    planes = {
        k: (tuple(np.asarray(n) / np.linalg.norm(n)), d)
        for k, (n, d) in KNOWN_PLANES.items()
        if k < 3
    }
    data, used = simulate_data(
        real, rx90, "plane-unknown", 120, rng, Noise(sensor=1e-5), planes=planes
    )
    touches = jaxcal.plane_term(rx90, data.joints, used, True, plane_ids=data.ids)
    out = {
        "robot": "rx90 (simulated), positions + three unknown planes",
        "kk_base_lever_m": kk_base_lever(rx90),
        "general_base_sees_more": general_base_sees_more(rx90, (positions, touches)),
    }
    for label, regular in (("kk", False), ("general", True)):
        result = jaxcal.calibrate(rx90, (positions, touches), regular_base=regular)
        out[label] = figures(result, held, truth)
    return out


def unregistered_irb(root: Path) -> dict:
    """The IRB 120 point-1 file with base and joint 1 at the usual convention (identity)."""
    folder = root / "irb120-wu2015"
    doc = tomllib.loads((folder / "irb120_cal_point1_meas.toml").read_text())
    doc.pop("base", None)
    joint1 = doc["joint"][0]
    for key in ("alpha", "d", "theta", "beta"):
        joint1.pop(key, None)
    robot = jaxcal.robot_from_dict(doc, "irb120 (registration removed)")
    data = jaxcal.load_data(folder / "cal_point1_meas.csv", robot, "position")
    term = jaxcal.position_term(robot, data.joints, data.targets)
    # The split of `jaxcal calibrate --holdout 0.25 --seed 0`.
    (fit,), (held,) = jaxcal.split_holdout([term], 0.25, np.random.default_rng(0))
    out = {"robot": "irb120 point 1, registration removed", "kk_base_lever_m": kk_base_lever(robot)}
    for label, regular in (("kk", False), ("general", True)):
        result = jaxcal.calibrate(robot, fit, regular_base=regular)
        score = jaxcal.validate(result.robot, held)
        out[label] = {
            "status": result.status,
            "rank": result.identifiability.rank,
            "rms_mm": 1e3 * result.rms_after,
            "held_out_mean_mm": 1e3 * score["mean"],
            "held_out_max_mm": 1e3 * score["max"],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--realdata", type=Path, help="the shared real data folder")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    jaxcal.configure_runtime(cpu_devices=1)
    rows = [simulated(), known_planes(4), known_planes(3), positions_with_touches()]
    if args.realdata:
        rows.append(unregistered_irb(args.realdata))
    for row in rows:
        seen = row.get("general_base_sees_more")
        more = "" if seen is None else f"; the general base identifies more: {seen}"
        print(f"{row['robot']}: KK base lever {row['kk_base_lever_m']:.3g} m{more}")
        for label in ("kk", "general"):
            r = row[label]
            print(
                f"  {label:8s} {r['status']:12s} rank {r['rank']}  RMS {r['rms_mm']:.3f} mm  "
                f"held-out mean {r['held_out_mean_mm']:.3f} mm, max {r['held_out_max_mm']:.3f}"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
