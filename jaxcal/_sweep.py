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
    """How the trials of a chunk are batched: "map" (one compiled loop over each device's
    trials, each solve stopping at its own iteration count) on CPU devices, where vmap only
    adds work (every trial iterates as long as the slowest; measured on one device in
    benchmarks/bench_sweep.py: 1.7x fewer trials/s); "vmap" on accelerators, where batching
    feeds the device. Either way the trials are split over the mesh's devices, and results
    agree to the solver's tolerance."""
    on_cpu = all(d.platform == "cpu" for d in mesh.devices.flat)
    return "map" if on_cpu else "vmap"


def device_mesh() -> Mesh:
    """A one-axis mesh over every device (of every process): trials are split across it."""
    return Mesh(np.array(jax.devices()), ("trials",))


@partial(jax.jit, static_argnums=(0, 1), static_argnames=("mode", "mesh"))
def _run_chunk(
    setup,
    structure,
    nominal,
    planes_rows,
    regroup,
    key_data,
    level,
    sensor,
    joint_noise,
    low,
    high,
    options,
    mode="vmap",
    mesh=None,
):
    one = partial(trial, setup, structure, nominal, planes_rows, regroup)
    settings = (level, sensor, joint_noise, low, high, options)
    if mode == "vmap":
        keys = jax.random.wrap_key_data(key_data)
        return jax.vmap(one, in_axes=(0,) + (None,) * 6)(keys, *settings)

    def local(data):
        keys = jax.random.wrap_key_data(data)
        return jax.lax.map(lambda key: one(key, *settings, sequential=True), keys)

    if mesh is None or mesh.devices.size == 1:
        return local(key_data)
    # Each device loops over its own share of the trials (a loop over a sharded axis would
    # not be split by the partitioner); nothing is exchanged between the devices, so the
    # replication checks have nothing to check.
    per_device = jax.shard_map(
        local, mesh=mesh, in_specs=P("trials"), out_specs=P("trials"), check_vma=False
    )
    return per_device(key_data)


def run_chunk(
    setup, robot: Robot, planes_rows, regroup, keys, cell: Cell, options, mesh=None, mode=None,
    size=None,
):  # fmt: skip
    """Run one chunk of trials (keys (T,)) of a cell, split over the mesh's devices;
    ``mode``: "map" or "vmap" (default: `batching`); ``size``: pad the chunk to this many
    trials (repeating the last key), so chunks of a study share one compiled program.

    Under `jax.distributed` the mesh spans every process's devices: each process computes
    the same keys, hands its devices their share (`jax.make_array_from_callback`), and gets
    every trial's outputs back (`process_allgather`)."""
    mesh = mesh or device_mesh()
    mode = mode or batching(mesh)
    n_devices = mesh.devices.size
    data = np.asarray(jax.random.key_data(keys))
    count = data.shape[0]
    target = max(count, size or count)
    padded = -(-target // n_devices) * n_devices
    if padded != count:
        data = np.concatenate([data, np.repeat(data[-1:], padded - count, axis=0)])
    sharding = NamedSharding(mesh, P("trials"))
    key_data = jax.make_array_from_callback(data.shape, sharding, lambda index: data[index])
    low, high = (jnp.asarray(b) for b in robot.joint_bounds())
    out = _run_chunk(
        setup,
        robot.structure,
        robot.params,
        jnp.asarray(planes_rows),
        jnp.asarray(regroup),
        key_data,
        cell.error_level,
        cell.noise,
        cell.joint_noise,
        low,
        high,
        options,
        mode=mode,
        mesh=mesh,
    )
    if jax.process_count() > 1:  # trials sharded across processes: gather every share
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return {k: np.asarray(v)[:count] for k, v in out.items()}


@partial(jax.jit, static_argnums=3)
def _trial_keys(seed, cell, start, count: int):
    base = jax.random.fold_in(jax.random.key(seed), cell)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(start + jnp.arange(count))


def trial_keys(seed: int, cell: int, start: int, count: int):
    """The PRNG keys of trials start .. start + count - 1 of a cell: from (seed, cell, trial)
    alone, so results do not depend on chunking. (Jitted: eager, it cost ~5 ms a chunk.)"""
    return _trial_keys(
        jnp.asarray(seed, dtype=jnp.uint32), jnp.asarray(cell), jnp.asarray(start), count
    )


TRIAL_OUTPUTS = (
    "data_ok", "status", "iterations", "initial_error", "final_rms", "base_error", "z_rms",
)  # fmt: skip


class TrialRunner:
    """Runs the trials of a study's cells, as `jaxcal sweep` does, without writing anything.

    Each (method, solver, n_configs) setup (the structural identifiability analysis and the
    regrouping matrix) is computed once and kept; chunks are padded to one size, so a cell
    setup compiles once. The trials of a chunk are split over every device (of every process,
    under `jax.distributed`), and every process gets every trial's outputs back.

        runner = jaxcal.TrialRunner(jaxcal.load_study("study.toml"))
        out = runner.run(0, start=0, count=64)  # cell 0, trials 0..63

    ``run`` returns per-trial NumPy arrays: ``data_ok`` (every configuration was found),
    ``status`` (the solver's code), ``iterations``, ``initial_error`` (median position error
    of the nominal robot, m), ``final_rms`` (held-out residual RMS after calibration),
    ``base_error`` (largest error of the identified base parameters) and ``z_rms`` (the
    noisy-minus-clean estimate in predicted standard deviations, RMS; NaN without a usable
    noise-free twin). ``mode``: "map" or "vmap" (default `batching` of the mesh).
    """

    def __init__(self, study: Study, mesh: Mesh | None = None, mode: str | None = None):
        self.study = study
        self.mesh = mesh or device_mesh()
        self.mode = mode or batching(self.mesh)
        self.options = SolverOptions(max_iterations=study.max_iterations)
        self._setups: dict = {}

    def cell(self, cell) -> Cell:
        return cell if isinstance(cell, Cell) else self.study.cells()[int(cell)]

    def setup(self, cell):
        """(setup, regroup, planes rows, identifiability) of a cell (see `method_setup`)."""
        cell = self.cell(cell)
        key = (cell.method, cell.solver, cell.n_configs)
        if key not in self._setups:
            self._setups[key] = method_setup(self.study, *key)
        return self._setups[key]

    def run(self, cell, start: int = 0, count: int | None = None, size: int | None = None):
        """Trials ``start .. start + count - 1`` of ``cell`` (a `Cell` or its index; count
        defaults to the rest of the study), in chunks of the study's chunk size (``size``)."""
        cell = self.cell(cell)
        count = self.study.trials - start if count is None else count
        chunk = size or min(self.study.chunk, self.study.trials)
        setup, regroup, planes_rows, _ = self.setup(cell)
        parts = []
        for begin in range(start, start + count, chunk):
            n = min(chunk, start + count - begin)
            keys = trial_keys(self.study.seed, cell.index, begin, n)
            parts.append(
                run_chunk(
                    setup,
                    self.study.robot,
                    planes_rows,
                    regroup,
                    keys,
                    cell,
                    self.options,
                    self.mesh,
                    mode=self.mode,
                    size=chunk,
                )  # fmt: skip
            )
        if not parts:
            return {k: np.zeros(0) for k in TRIAL_OUTPUTS}
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def run_study(study: Study, out_dir: Path, quiet: bool = False) -> list[dict]:
    """Run (or resume) a study, writing trials.csv as each chunk finishes, then summary.json
    and the plots; returns the summary.

    Under `jax.distributed` (several processes, each with its devices) every process runs
    this with the same arguments: the trials of each chunk are split over all devices, every
    process gets all of them back (`run_chunk`), and only process 0 writes files and shows
    progress (docs/performance.md has the launch commands)."""
    writer = jax.process_index() == 0
    if writer:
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
    if writer:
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
                    "processes": jax.process_count(),
                },
                indent=2,
            )
            + "\n",
        )
    runner = TrialRunner(study)
    total = len(cells) * study.trials
    bar = progress(total, quiet=quiet or not writer, unit="trials", initial=len(done))
    size = min(study.chunk, study.trials)
    for cell in cells:
        for start in range(0, study.trials, study.chunk):
            count = min(study.chunk, study.trials - start)
            if all((cell.index, t) in done for t in range(start, start + count)):
                continue
            out = runner.run(cell, start, count, size=size)
            rows = [
                r
                for r in rows
                if not (r["cell"] == cell.index and start <= r["trial"] < start + count)
            ]
            rows += rows_for(cell, start, out)
            if writer:
                write_text_atomic(
                    trials_path, csv_text(sorted(rows, key=lambda r: (r["cell"], r["trial"])))
                )
            bar.update(count, label=f"{cell.method}/{cell.solver} level {cell.error_level:g}")
    bar.close()
    summary = summarise(cells, rows)
    if writer:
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
    if jax.process_index() != 0:  # under jax.distributed, process 0 reports
        return 0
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
