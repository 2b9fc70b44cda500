"""The README's "Real robots" figures, measured on the shared real data sets.

    .venv/bin/python benchmarks/real_data.py [--realdata ../shared/realdata] [--json FILE]

Each calibration is judged by data it was not fitted to, in the source's own metric:

* MUKCa Pandas (point method, ball in two sockets 50 mm apart): calibrated on one position of
  the tool, scored on every other position (mean distance of each predicted ball centre to
  the mean of its socket, and the socket distance against 50 mm), for every choice of the
  training position; also the fit of all positions at once (the floor the model reaches).
* ABB IRB 120 (three tool points per configuration): one robot with three point tools from
  all 108 rows, 6-fold cross-validation over the 36 configurations (held-out mean error,
  three random partitions); and each single-point file alone with a quarter held out (three
  seeds). The set ``irb120_gains`` does the same with every joint's gain error calibrated.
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


def _with_gains(doc: dict, gains: bool) -> dict:
    """A robot file's table with every joint's gain error k_j a parameter (or as filed)."""
    return {**doc, "gains": True} if gains else doc


def irb120(root: Path, prior, folds: int = 6, gains: bool = False, splits: int = 3) -> dict:
    """The three-tool robot's cross-validation over ``splits`` random partitions of the 36
    configurations into ``folds`` folds, and each single-point file with a quarter held out
    (the same ``splits`` seeds); ``gains``: joint gain errors calibrated too."""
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
    robot = jaxcal.robot_from_dict(_with_gains(doc, gains), source="irb120 three tools")
    joints = datasets[0].joints
    n = joints.shape[0]
    held_means, nominal_means, statuses, seconds, rejected = [], [], [], [], []
    partitions = [np.random.default_rng(seed).permutation(n) for seed in range(splits)]
    for order, fold in ((o, f) for o in partitions for f in range(folds)):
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
    for k, seed in ((k, seed) for k in (1, 2, 3) for seed in range(splits)):
        path = folder / f"irb120_cal_point{k}_meas.toml"
        one = jaxcal.robot_from_dict(_with_gains(tomllib.loads(path.read_text()), gains))
        data = datasets[k - 1]
        term = jaxcal.position_term(one, data.joints, data.targets)
        train_terms, held_terms = jaxcal.split_holdout([term], 0.25, np.random.default_rng(seed))
        result = jaxcal.calibrate(one, train_terms, prior=prior)
        single.append(
            {
                "file": f"cal_point{k}_meas.csv",
                "seed": seed,
                "status": result.status,
                "tool_form": result.tool_form,
                "iterations": result.iterations,
                "rejected": len(result.rejected),
                "held_out_mean": jaxcal.validate(result.robot, held_terms)["mean"],
                "nominal_mean": jaxcal.validate(one, held_terms)["mean"],
            }
        )
    per_split = np.reshape(held_means, (splits, folds)).sum(axis=1) / n
    return {
        "prior": dataclasses.asdict(prior) if prior else None,
        "gains": gains,
        "folds": folds,
        "cv_mean": float(per_split[0]),
        "cv_means": [float(v) for v in per_split],
        "nominal_mean": float(np.sum(nominal_means[:folds]) / n),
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
    parser.add_argument("--sets", default="panda_1,panda_2,irb120,irb120_gains")
    args = parser.parse_args(argv)
    jaxcal.configure_runtime(cache_dir=None)
    root = Path(args.realdata)
    out = {}
    for name in args.sets.split(","):
        for label, prior in (("no prior", None), ("prior", PANDA_PRIOR if "panda" in name
                                                    else IRB_PRIOR)):  # fmt: skip
            started = time.perf_counter()
            if "panda" in name:
                result = panda(root, name, prior)
            else:
                result = irb120(root, prior, gains=name.endswith("_gains"))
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
                splits = ", ".join(f"{v * 1e3:.3f}" for v in result["cv_means"][1:])
                print(
                    f"  3 tools, 108 rows, {result['folds']}-fold CV: held-out mean "
                    f"{result['nominal_mean'] * 1e3:.2f} -> {result['cv_mean'] * 1e3:.3f} mm "
                    f"(other partitions {splits}); {sorted(set(result['statuses']))}; "
                    f"{max(result['seconds']):.1f} s max; rejected per fold {result['rejected']}"
                )
                for entry in result["single"]:
                    print(
                        f"  {entry['file']} (seed {entry['seed']}): {entry['status']} "
                        f"({entry['tool_form']} tool), held-out mean "
                        f"{entry['nominal_mean'] * 1e3:.2f} -> "
                        f"{entry['held_out_mean'] * 1e3:.3f} mm, {entry['rejected']} rejected"
                    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
