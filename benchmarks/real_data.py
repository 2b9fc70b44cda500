"""The README's "Real robots" figures, measured on the shared real data sets.

    .venv/bin/python benchmarks/real_data.py [--realdata ../shared/realdata] [--json FILE]

Each calibration is judged by data it was not fitted to, in the source's own metric:

* MUKCa Pandas (point method, ball in two sockets 50 mm apart): calibrated on one position of
  the tool, scored on every other position (mean distance of each predicted ball centre to
  the mean of its socket, and the socket distance against 50 mm), for every choice of the
  training position; also the fit of all positions at once (the floor the model reaches).
* ABB IRB 120 (three tool points per configuration): one robot with three point tools from
  all 108 rows, 6-fold cross-validation over the 36 configurations (held-out mean error);
  and each single-point file alone with a quarter held out.
* Timing: wall time of each calibration, compile included, in a fresh process per data set.

The data are not in the repository (the IRB 120 files have no licence); pass their folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import re
import time
import tomllib
from pathlib import Path

import numpy as np

import jaxcal

PANDA_PRIOR = jaxcal.PriorSpec(length=2e-3, angle=5e-3)
IRB_PRIOR = jaxcal.PriorSpec(length=1e-3, angle=2e-3)


def panda(root: Path, robot_name: str, prior) -> dict:
    folder = root / "panda-mukca"
    robot = jaxcal.load_robot(folder / "panda_ball.toml")
    method = jaxcal.get_method("point")
    context = jaxcal.Context(distances={(0, 1): 0.05})
    files = sorted(glob.glob(str(folder / robot_name / "*.csv")))

    def term(path):
        return method.build_term(robot, jaxcal.load_data(path, robot, "point"), context)

    terms = {Path(f).stem: term(f) for f in files}
    rows = []
    for train, train_term in terms.items():
        started = time.perf_counter()
        result = jaxcal.calibrate(robot, train_term, prior=prior)
        seconds = time.perf_counter() - started
        tests = {}
        for test, test_term in terms.items():
            if test == train:
                continue
            before, after = (
                jaxcal.validate(robot, test_term),
                jaxcal.validate(result.robot, test_term),
            )
            tests[test] = {
                "mae_before": before["mean"],
                "mae_after": after["mean"],
                "socket_distance": after["point_distances"][0]["distance"],
            }
        rows.append(
            {
                "train": train,
                "status": result.status,
                "iterations": result.iterations,
                "seconds": seconds,
                "train_mae": jaxcal.validate(result.robot, train_term)["mean"],
                "rejected": [r["configuration"] for r in result.rejected],
                "tests": tests,
            }
        )
    return {"robot": robot_name, "prior": dataclasses.asdict(prior) if prior else None,
            "rows": rows}  # fmt: skip


def irb120(root: Path, prior, folds: int = 6) -> dict:
    folder = root / "irb120-wu2015"
    base = jaxcal.load_robot(folder / "irb120_cal_point1_meas.toml")
    points, datasets = [], []
    for k in (1, 2, 3):
        text = (folder / f"irb120_cal_point{k}_meas.toml").read_text()
        found = re.search(r"point \(m\) in frame 6 = \[([^\]]*)\]", text)
        points.append([float(v) for v in found.group(1).split(",")])
        datasets.append(jaxcal.load_data(folder / f"cal_point{k}_meas.csv", base, "position"))
    # One robot, three point tools: the point-1 file with its [tool] replaced.
    doc = tomllib.loads((folder / "irb120_cal_point1_meas.toml").read_text())
    doc["tool"] = [{"name": f"p{k}", "point": p} for k, p in enumerate(points, start=1)]
    robot = jaxcal.robot_from_dict(doc, source="irb120 three tools")
    joints = datasets[0].joints
    n = joints.shape[0]
    rng = np.random.default_rng(0)
    order = rng.permutation(n)
    held_means, nominal_means, statuses, seconds, rejected = [], [], [], [], []
    for fold in range(folds):
        test = np.sort(order[fold::folds])
        train = np.setdiff1d(np.arange(n), test)

        def term(rows):
            return jaxcal.position_term(
                robot,
                np.concatenate([d.joints[rows] for d in datasets]),
                np.concatenate([d.targets[rows] for d in datasets]),
                tools=np.repeat(np.arange(3), len(rows)),
            )

        started = time.perf_counter()
        result = jaxcal.calibrate(robot, term(train), prior=prior)
        seconds.append(time.perf_counter() - started)
        statuses.append(result.status)
        rejected.append(len(result.rejected))
        held_means.append(jaxcal.validate(result.robot, term(test))["mean"] * len(test))
        nominal_means.append(jaxcal.validate(robot, term(test))["mean"] * len(test))
    single = []
    for k in (1, 2, 3):
        one = jaxcal.load_robot(folder / f"irb120_cal_point{k}_meas.toml")
        data = datasets[k - 1]
        term = jaxcal.position_term(one, data.joints, data.targets)
        train_terms, held_terms = jaxcal.split_holdout([term], 0.25, np.random.default_rng(0))
        result = jaxcal.calibrate(one, train_terms, prior=prior)
        single.append(
            {
                "file": f"cal_point{k}_meas.csv",
                "status": result.status,
                "tool_form": result.tool_form,
                "iterations": result.iterations,
                "rejected": len(result.rejected),
                "held_out_mean": jaxcal.validate(result.robot, held_terms)["mean"],
                "nominal_mean": jaxcal.validate(one, held_terms)["mean"],
            }
        )
    return {
        "prior": dataclasses.asdict(prior) if prior else None,
        "folds": folds,
        "cv_mean": float(np.sum(held_means) / n),
        "nominal_mean": float(np.sum(nominal_means) / n),
        "statuses": statuses,
        "rejected": rejected,
        "seconds": seconds,
        "single": single,
    }


def real_data_parser(description: str) -> argparse.ArgumentParser:
    """The options of the real-data scripts: --realdata (default ../shared/realdata beside the
    checkout) and --json."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--realdata", default=str(Path(__file__).resolve().parents[2] /
                                                   "shared" / "realdata"))  # fmt: skip
    parser.add_argument("--json", default=None)
    return parser


def main(argv=None) -> int:
    parser = real_data_parser(__doc__.splitlines()[0])
    parser.add_argument("--sets", default="panda_1,panda_2,irb120")
    args = parser.parse_args(argv)
    jaxcal.configure_runtime(cache_dir=None)
    root = Path(args.realdata)
    out = {}
    for name in args.sets.split(","):
        for label, prior in (("no prior", None), ("prior", PANDA_PRIOR if "panda" in name
                                                    else IRB_PRIOR)):  # fmt: skip
            started = time.perf_counter()
            result = panda(root, name, prior) if "panda" in name else irb120(root, prior)
            result["wall_seconds"] = time.perf_counter() - started
            out[f"{name} / {label}"] = result
            print(f"== {name} / {label} ({result['wall_seconds']:.0f} s)")
            if "panda" in name:
                for row in result["rows"]:
                    after = [t["mae_after"] for t in row["tests"].values()]
                    before = [t["mae_before"] for t in row["tests"].values()]
                    gaps = [t["socket_distance"] for t in row["tests"].values()]
                    print(
                        f"  train {row['train']:<13} {row['status']:<12} "
                        f"{row['iterations']:>3} it {row['seconds']:5.1f} s  train MAE "
                        f"{row['train_mae'] * 1e3:.3f} mm  held-out MAE {np.mean(before) * 1e3:.2f}"
                        f" -> {np.mean(after) * 1e3:.3f} mm (worst {max(after) * 1e3:.3f})  "
                        f"sockets {min(gaps) * 1e3:.2f}-{max(gaps) * 1e3:.2f} mm"
                        + (f"  rejected {row['rejected']}" if row["rejected"] else "")
                    )
                    for test, t in row["tests"].items():
                        print(
                            f"      {test:<13} {t['mae_before'] * 1e3:6.2f} -> "
                            f"{t['mae_after'] * 1e3:.3f} mm, sockets "
                            f"{t['socket_distance'] * 1e3:.2f} mm"
                        )
            else:
                print(
                    f"  3 tools, 108 rows, {result['folds']}-fold CV: held-out mean "
                    f"{result['nominal_mean'] * 1e3:.2f} -> {result['cv_mean'] * 1e3:.3f} mm; "
                    f"{sorted(set(result['statuses']))}; {max(result['seconds']):.1f} s max; "
                    f"rejected per fold {result['rejected']}"
                )
                for entry in result["single"]:
                    print(
                        f"  {entry['file']}: {entry['status']} ({entry['tool_form']} tool), "
                        f"held-out mean {entry['nominal_mean'] * 1e3:.2f} -> "
                        f"{entry['held_out_mean'] * 1e3:.3f} mm, {entry['rejected']} rejected"
                    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
