"""Monte Carlo calibration studies (`jaxcal sweep`): chunked, batched, sharded over devices.

The trials of a chunk (`_trial.trial`, one pure function of a PRNG key) run as one compiled
call: `lax.map` on a single CPU device, `vmap` on accelerators and device meshes (see
`batching`), with the trial axis sharded over a one-axis `jax.sharding.Mesh` of every device.
Every chunk is padded to the study's chunk size, so a study compiles one program per cell
setup. Keys come from (seed, cell, trial), so results do not depend on the chunk size or the
number of devices, and an interrupted study resumes by skipping the chunks already in
trials.csv. Study files: `_study`; outputs and plots: `_study_output`.
"""

from __future__ import annotations

import json
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ._basin import applies, make_plan
from ._calibrate import structural_identifiability
from ._files import json_safe, write_text_atomic
from ._methods import Context, get_method
from ._problem import Problem
from ._progress import progress
from ._robot import Robot, with_point_tools
from ._solvers import SolverOptions
from ._study import Cell, Study, load_study
from ._study_output import csv_text, read_rows, rows_for, summarise, write_plots
from ._trial import PointForm, Setup, regroup_matrix, trial


def method_setup(study: Study, method: str, solver: str, n_configs: int):
    """Static setup of a cell (kept set from the structural analysis; the robust solve's plan
    for planar data with LM unless the study's strategy is plain), the regrouping matrix
    mapping the truth's dropped parameters onto its base parameters, the planes' rows and the
    analysis itself."""
    robot = study.robot
    rng = np.random.default_rng(study.seed)
    spec = get_method(method)
    term = spec.template_term(robot, Context(planes=study.planes), rng)
    problem = Problem(robot.structure, (term,))
    ident = structural_identifiability(robot, problem, seed=study.seed)
    names = problem.parameter_names
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    regroup, dropped = regroup_matrix(names, ident, kept, problem.n_unknowns)
    planes_rows = (
        np.stack([study.planes[p].row() for p in sorted(study.planes)])
        if spec.planar
        else np.zeros((0, 10))
    )
    robust = study.strategy == "robust" and applies(problem, solver)
    setup = Setup(
        method=method,
        solver=solver,
        n_configs=n_configs,
        held_out=study.held_out,
        group_size=study.group_size,
        kept=kept,
        charts=term.charts if spec.planar else (),
        plane_ids=tuple(sorted(study.planes)) if spec.planar else (),
        regroup_dropped=dropped,
        plan=make_plan(robot, problem, ident, study.seed) if robust else None,
        point_form=_point_form(study, method) if robust else None,
    )
    return setup, regroup, planes_rows, ident


def _point_form(study: Study, method: str) -> PointForm | None:
    """The second try of a robust trial: the tools as points, with their own structural base
    set and plan (what `calibrate` does when the file's tool form does not end well; None
    when the robot's tools are points already)."""
    regular = with_point_tools(study.robot)
    if regular is study.robot:
        return None
    term = get_method(method).template_term(
        regular, Context(planes=study.planes), np.random.default_rng(study.seed)
    )
    problem = Problem(regular.structure, (term,))
    ident = structural_identifiability(regular, problem, seed=study.seed)
    return PointForm(
        structure=regular.structure,
        nominal=tuple(float(v) for v in np.asarray(regular.params)),
        kept=tuple(int(i) for i in np.flatnonzero(ident.kept_mask)),
        plan=make_plan(regular, problem, ident, study.seed),
    )


def batching(mesh: Mesh) -> str:
    """How the trials of a chunk are batched: "map" (one compiled loop over the trials, each
    solve stopping at its own iteration count) on a single CPU device, where vmap only adds
    work (every trial iterates as long as the slowest; measured in benchmarks/run.py: 1.7x
    fewer trials/s); "vmap" elsewhere, where batching feeds an accelerator or the devices of
    the mesh. Results agree to the solver's tolerance either way."""
    single_cpu = mesh.devices.size == 1 and mesh.devices.flat[0].platform == "cpu"
    return "map" if single_cpu else "vmap"


def device_mesh() -> Mesh:
    """A one-axis mesh over every device: trials are split across it."""
    return Mesh(np.array(jax.devices()), ("trials",))


@partial(jax.jit, static_argnums=(0, 1), static_argnames=("mode",))
def _run_chunk(
    setup,
    structure,
    nominal,
    planes_rows,
    regroup,
    keys,
    level,
    sensor,
    joint_noise,
    low,
    high,
    options,
    mode="vmap",
):
    one = partial(trial, setup, structure, nominal, planes_rows, regroup)
    settings = (level, sensor, joint_noise, low, high, options)
    if mode == "map":
        return jax.lax.map(lambda key: one(key, *settings, sequential=True), keys)
    return jax.vmap(one, in_axes=(0,) + (None,) * 6)(keys, *settings)


def run_chunk(
    setup, robot: Robot, planes_rows, regroup, keys, cell: Cell, options, mesh=None, mode=None,
    size=None,
):  # fmt: skip
    """Run one chunk of trials (keys (T, ...)) of a cell, sharded over the mesh's devices;
    ``mode``: "map" or "vmap" (default: `batching`); ``size``: pad the chunk to this many
    trials (repeating the last key), so chunks of a study share one compiled program."""
    mesh = mesh or device_mesh()
    mode = mode or batching(mesh)
    n_devices = mesh.devices.size
    count = keys.shape[0]
    target = max(count, size or count)
    padded = -(-target // n_devices) * n_devices
    if padded != count:
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], padded - count, axis=0)])
    keys = jax.device_put(keys, NamedSharding(mesh, P("trials")))
    low, high = (jnp.asarray(b) for b in robot.joint_bounds())
    out = _run_chunk(
        setup,
        robot.structure,
        robot.params,
        jnp.asarray(planes_rows),
        jnp.asarray(regroup),
        keys,
        cell.error_level,
        cell.noise,
        cell.joint_noise,
        low,
        high,
        options,
        mode=mode,
    )
    if jax.process_count() > 1:  # trials sharded across hosts: gather every host's share
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return {k: np.asarray(v)[:count] for k, v in out.items()}


def trial_keys(seed: int, cell: int, start: int, count: int):
    base = jax.random.fold_in(jax.random.key(seed), cell)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + count))


def run_study(study: Study, out_dir: Path, quiet: bool = False) -> list[dict]:
    """Run (or resume) a study, writing trials.csv as each chunk finishes, then summary.json
    and the plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    trials_path = out_dir / "trials.csv"
    meta_path = out_dir / "study.json"
    cells = study.cells()
    rows: list[dict] = []
    if trials_path.exists():
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        if meta.get("digest") != study.digest:
            raise ValueError(
                f"{out_dir}: holds results of another study (another study or robot file, or "
                "other --trials/--seed); use a new --out folder"
            )
        rows = read_rows(trials_path)
    done = {(r["cell"], r["trial"]) for r in rows}
    write_text_atomic(
        meta_path,
        json.dumps(
            {
                "study": str(study.path),
                "robot": str(study.robot_path),
                "digest": study.digest,
                "trials": study.trials,
                "seed": study.seed,
                "devices": [str(d) for d in jax.devices()],
            },
            indent=2,
        )
        + "\n",
    )
    mesh = device_mesh()
    options = SolverOptions(max_iterations=study.max_iterations)
    total = len(cells) * study.trials
    bar = progress(total, quiet=quiet, unit="trials", initial=len(done))
    setups = {}
    for cell in cells:
        key = (cell.method, cell.solver, cell.n_configs)
        if key not in setups:
            setups[key] = method_setup(study, *key)
        setup, regroup, planes_rows, _ = setups[key]
        for start in range(0, study.trials, study.chunk):
            size = min(study.chunk, study.trials - start)
            if all((cell.index, t) in done for t in range(start, start + size)):
                continue
            keys = trial_keys(study.seed, cell.index, start, size)
            out = run_chunk(
                setup, study.robot, planes_rows, regroup, keys, cell, options, mesh,
                size=min(study.chunk, study.trials),
            )  # fmt: skip
            rows = [
                r
                for r in rows
                if not (r["cell"] == cell.index and start <= r["trial"] < start + size)
            ]
            rows += rows_for(cell, start, out)
            write_text_atomic(
                trials_path, csv_text(sorted(rows, key=lambda r: (r["cell"], r["trial"])))
            )
            bar.update(size, label=f"{cell.method}/{cell.solver} level {cell.error_level:g}")
    bar.close()
    summary = summarise(cells, rows)
    write_text_atomic(out_dir / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    write_plots(summary, out_dir)
    return summary


def add_command(sub) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo calibration study")
    p.add_argument("study", help="study file (TOML, see README)")
    p.add_argument("--out", required=True, help="folder for trials.csv, summary.json, plots")
    p.add_argument("--trials", type=int, default=None, help="trials per cell (file's default)")
    p.add_argument("--seed", type=int, default=None, help="seed (file's default)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true")
    p.set_defaults(run=run_command)


def run_command(args) -> int:
    """`jaxcal sweep STUDY.toml --out DIR [--trials N] [--seed S]`."""
    study = load_study(args.study, trials=args.trials, seed=args.seed)
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir}: exists and is not a folder; give a folder for --out")
    if out_dir.resolve() in (study.path.resolve().parent,) and not args.force:
        raise ValueError(f"{out_dir}: is the study's own folder; write results elsewhere")
    started = time.perf_counter()
    summary = run_study(study, out_dir, quiet=args.quiet)
    print(
        f"{'method':<14} {'solver':<6} {'level':>7} {'N':>5} {'noise':>8} {'trials':>6} "
        f"{'conv %':>7} {'init err m':>11} {'final rms m':>12} {'std ratio':>9}"
    )

    def fmt(v, spec):
        return format(v, spec) if v is not None else "-"

    for e in summary:
        rate = 100 * e["converged_rate"] if e["converged_rate"] is not None else None

        print(
            f"{e['method']:<14} {e['solver']:<6} {e['error_level']:>7g} {e['n_configs']:>5} "
            f"{e['noise']:>8g} {e['trials']:>6} "
            f"{fmt(rate, '7.1f'):>7} "
            f"{fmt(e['initial_error_median_m'], '11.4g'):>11} "
            f"{fmt(e['final_rms_median_m'], '12.3g'):>12} {fmt(e['std_ratio'], '9.3f'):>9}"
        )
    print(
        f"wrote {out_dir}/trials.csv, summary.json, convergence.png, accuracy_noise.png, "
        f"accuracy_configs.png in {time.perf_counter() - started:.1f} s on "
        f"{len(jax.devices())} device(s)"
    )
    return 0
