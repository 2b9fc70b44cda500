"""Designed against random measurement configurations, by Monte Carlo (issue 13).

    .venv/bin/python benchmarks/design_study.py [configs/sweeps/design.toml] [--out DIR]
        [--trials N]

The study file's keys are documented in its comments. For each method, K configurations are
designed once on the nominal robot (`jaxcal.design`); then in every trial a real robot
(nominal plus N(0, error_scale^2) on every parameter) is measured at the designed set and at
random sets of K, 2K, 3K configurations satisfying the same constraint, with the same noise:

* plane methods: the designed touches are the real robot's touches nearest to the designed
  nominal ones (the designed readings pulled onto the plane for the real robot, off it by the
  probe error along the normal, by the same Newton steps the simulator uses); random sets
  come from `jaxcal._simulate.simulate_data`;
* position: the real robot's terminal points at the designed (or random) readings, plus
  sensor noise.

Each set is calibrated (`jaxcal.calibrate`, Levenberg-Marquardt, no prior, the noise given)
and scored on ``held_out`` fresh measurements of the same real robot (noise-free): the RMS of
the method's residual (distance to the plane, or position error). Printed and written to
DIR/design_study.json and DIR/design_study.md (default benchmarks/results/): per method and
set, the trace of the scaled covariance (A, per unit noise, from the design's own report:
medians over its random draws) and the median and mean held-out RMS over trials, with the
ratio to the designed set's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))  # jaxcal from this checkout

import jax.numpy as jnp  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal._methods import Context, get_method  # noqa: E402
from jaxcal._planes import parse_planes  # noqa: E402
from jaxcal._priors import Plausibility  # noqa: E402
from jaxcal._problem import Problem  # noqa: E402
from jaxcal._sampling import _project_to_planes, random_joints  # noqa: E402
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data  # noqa: E402

KEYS = {
    "name": "design",
    "robot": "../puma560.toml",
    "methods": ["plane-known", "position"],
    "planes": ["0.3,0.2,-1.5"],
    "n_configs": 40,
    "multiples": [1, 2, 3],
    "criterion": "A",
    "candidates": 0,
    "steps": 300,
    "trials": 30,
    "error_scale": [0.001, 0.001],
    "noise": 1e-5,
    "joint_noise": 0.0,
    "held_out": 200,
    "seed": 0,
}


def read_study(path: Path) -> dict:
    study = dict(KEYS)
    doc = tomllib.loads(path.read_text())
    unknown = sorted(set(doc) - set(KEYS))
    if unknown:
        raise SystemExit(f"{path}: unknown key(s) {', '.join(unknown)}; keys are {list(KEYS)}")
    study.update(doc)
    study["robot_path"] = (path.parent / study["robot"]).resolve()
    return study


def designed_data(real, nominal, method, result, rng, noise: Noise):
    """The real robot's measurements at (near) the designed configurations."""
    kind = get_method(method).kind
    joints = np.asarray(result.joints)
    if kind == "plane":
        normals = np.array([result.planes[p].normal for p in result.plane_ids])
        offsets = np.array([result.planes[p].offset for p in result.plane_ids])
        shifts = noise.sensor * rng.normal(size=len(joints))
        touched, gap = _project_to_planes(
            real.structure,
            real.params,
            jnp.asarray(joints),
            jnp.asarray(normals),
            jnp.asarray(offsets + shifts),
            jnp.asarray(real.joint_bounds()[0]),
        )
        touched = np.asarray(touched)
        assert np.max(np.abs(np.asarray(gap))) < 1e-10, "a designed touch missed the plane"
        readings = touched + noise.joints * rng.normal(size=touched.shape)
        return jaxcal.plane_term(nominal, readings, result.planes, False, result.plane_ids)
    points = np.asarray(jaxcal.terminal_point(real, joints))
    measured = points + noise.sensor * rng.normal(size=points.shape)
    readings = joints + noise.joints * rng.normal(size=joints.shape)
    return jaxcal.position_term(nominal, readings, measured)


def random_data(real, nominal, method, n, rng, noise: Noise, planes):
    dataset, used = simulate_data(real, nominal, method, n, rng, noise, planes)
    return get_method(method).build_term(nominal, dataset, Context(planes=used))


def held_out_data(real, nominal, method, n, rng, planes):
    """Noise-free measurements of the real robot at fresh configurations."""
    if get_method(method).planar:
        return random_data(real, nominal, method, n, rng, Noise(), planes)
    joints = random_joints(real, n, rng)
    return jaxcal.position_term(nominal, joints, np.asarray(jaxcal.terminal_point(real, joints)))


def run_method(study: dict, nominal, method: str, log) -> list[dict]:
    k = int(study["n_configs"])
    planes = parse_planes(study["planes"]) if get_method(method).planar else {}
    started = time.perf_counter()
    result = jaxcal.design(
        nominal,
        method,
        k,
        Context(planes=planes),
        criterion=study["criterion"],
        n_candidates=study["candidates"] or None,
        seed=study["seed"],
        steps=study["steps"],
    )
    log(
        f"{method}: designed {k} configurations in {time.perf_counter() - started:.1f} s; "
        f"{study['criterion']} = {result.value:.4g} (selection {result.pool_value:.4g}, "
        f"random {result.random_value:.4g}); as precise as "
        f"{result.trace_covariance['equivalent_random']:.2f} K random (trace of covariance)"
    )
    length, angle = study["error_scale"]
    noise = Noise(sensor=study["noise"], joints=study["joint_noise"])
    rng = np.random.default_rng(study["seed"] + 1)
    sets = ["designed"] + [f"random {m}K" for m in study["multiples"]]
    scores = {name: [] for name in sets}
    statuses = {name: 0 for name in sets}
    identifiability = None
    for trial in range(int(study["trials"])):
        real = perturb(nominal, ErrorScale(length, angle, angle), rng)
        held = held_out_data(real, nominal, method, int(study["held_out"]), rng, planes)
        terms = {"designed": designed_data(real, nominal, method, result, rng, noise)}
        for m in study["multiples"]:
            terms[f"random {m}K"] = random_data(real, nominal, method, m * k, rng, noise, planes)
        for name, term in terms.items():
            if identifiability is None:
                problem = Problem(nominal.structure, (term,))
                identifiability = jaxcal.structural_identifiability(nominal, problem)
            calibrated = jaxcal.calibrate(
                nominal,
                term,
                identifiability=identifiability,
                noise=max(study["noise"], 1e-12),
                allow_weak_data=True,
                plausible=Plausibility(enabled=False),
            )
            statuses[name] += calibrated.converged
            scores[name].append(jaxcal.validate(calibrated.robot, held)["rms"])
        log(f"  trial {trial + 1}/{study['trials']}", end="\r")
    log("")
    trace = result.trace_covariance
    design_rms = float(np.median(scores["designed"]))
    rows = []
    for name in sets:
        if name == "designed":
            a_value, n = trace["design"], k
        else:
            m = int(name.split()[1][:-1])
            a_value, n = trace.get(f"random_{m}x", float("nan")), m * k
        values = np.asarray(scores[name])
        rows.append(
            {
                "method": method,
                "set": name,
                "n_configs": n,
                "trace_covariance": a_value,
                "trace_ratio": a_value / trace["design"],
                "held_out_rms_median": float(np.median(values)),
                "held_out_rms_mean": float(np.mean(values)),
                "held_out_ratio": float(np.median(values)) / design_rms,
                "converged": statuses[name],
                "trials": int(study["trials"]),
            }
        )
    rows.append(
        {
            "method": method,
            "set": "design report",
            "criterion": result.criterion,
            "value": result.value,
            "pool_value": result.pool_value,
            "random_value": result.random_value,
            "equivalent_random": trace["equivalent_random"],
            "seconds": result.seconds,
        }
    )
    return rows


def table(rows: list[dict]) -> str:
    head = (
        "| method | set | configurations | trace of covariance (scaled) | vs designed | "
        "held-out RMS (median) | vs designed | converged |\n|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        if r["set"] == "design report":
            continue
        lines.append(
            f"| {r['method']} | {r['set']} | {r['n_configs']} | {r['trace_covariance']:.3g} | "
            f"{r['trace_ratio']:.2f} | {r['held_out_rms_median'] * 1e6:.2f} um | "
            f"{r['held_out_ratio']:.2f} | {r['converged']}/{r['trials']} |"
        )
    return head + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", nargs="?", default=str(ROOT / "configs/sweeps/design.toml"))
    parser.add_argument("--out", default=str(HERE / "results"))
    parser.add_argument("--trials", type=int, help="override the study's trials")
    args = parser.parse_args(argv)
    jaxcal.configure_runtime()
    study = read_study(Path(args.study))
    if args.trials:
        study["trials"] = args.trials
    nominal = jaxcal.load_robot(study["robot_path"])

    def log(text, end="\n"):
        print(text, end=end, file=sys.stderr, flush=True)

    rows = []
    for method in study["methods"]:
        rows += run_method(study, nominal, method, log)
    text = table(rows)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = study["name"]
    settings = {k: v for k, v in study.items() if k != "robot_path"}
    doc = {"study": settings, "rows": rows}
    (out / f"{name}_study.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / f"{name}_study.md").write_text(text)
    print(f"wrote {out / f'{name}_study.json'} and {out / f'{name}_study.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
