"""`jaxcal design` (INTERFACE.md section 12): measurement configurations chosen by a design
criterion, written as a data file of the method without measurements.

The command-line side of `jaxcal._design`. Same rules as the other commands: a user mistake
raises ValueError (one line ``jaxcal: error: ...``, exit status 2), the output is written
atomically, an existing output is replaced only with ``--force`` and an input never is.
"""

from __future__ import annotations

import io
import math

from ._cli_common import UsageError, check_outputs, check_seed, print_json

DESIGN_NOTE = "a measurement design: joint readings to measure, no measurements yet"


def add_command(sub) -> None:
    from ._design import DEFAULT_CRITERION, DEFAULT_STEPS, DESIGN_CRITERIA, DESIGN_METHODS

    p = sub.add_parser(
        "design", help="measurement configurations that make the calibration most precise"
    )
    p.add_argument("robot")
    p.add_argument("--method", required=True, choices=DESIGN_METHODS)
    p.add_argument("--configs", type=int, required=True, help="K, configurations to design")
    p.add_argument("--out", required=True, help="data file to write (joints, plus plane)")
    p.add_argument(
        "--plane",
        action="append",
        metavar="[ID:]a,b,c|nx,ny,nz,d",
        help="plane methods: the plane touched (approximate for plane-unknown); repeat for "
        "several planes, which share the configurations (write --plane=... when negative)",
    )
    p.add_argument(
        "--criterion",
        choices=DESIGN_CRITERIA,
        default=DEFAULT_CRITERION,
        help="A: trace of the covariance (default), D: log-determinant, E: smallest "
        "singular value, O4: noise amplification index, V: mean prediction variance at "
        "random configurations (the expected held-out error)",
    )
    p.add_argument(
        "--candidates", type=int, help="random candidate configurations (default max(500, 25 K))"
    )
    p.add_argument(
        "--steps", type=int, default=DEFAULT_STEPS, help="gradient steps (0: selection only)"
    )
    p.add_argument(
        "--prior",
        metavar="length=S[,angle=S][,gain=S]",
        help="expected parameter errors scaling the criterion (default: the robot file's "
        "[prior], else 1 mm, 1 mrad, 1e-3)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the scores as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.set_defaults(run=run)


def format_design(robot, result, comment: str) -> str:
    """The design as CSV: ``q1 ... qn`` (radians / metres, full precision), plus the
    ``plane`` column for the plane methods, after ``#`` comment lines."""
    out = io.StringIO()
    for line in comment.splitlines():
        out.write(f"# {line}\n")
    columns = [f"q{j}" for j in range(1, robot.n_joints + 1)]
    if result.plane_ids is not None:
        columns.append("plane")
    out.write(",".join(columns) + "\n")
    for i, row in enumerate(result.joints):
        cells = [repr(float(v)) for v in row]
        if result.plane_ids is not None:
            cells.append(str(int(result.plane_ids[i])))
        out.write(",".join(cells) + "\n")
    return out.getvalue()


def _prior(text):
    from ._priors import PriorSpec

    if not text:
        return None
    try:
        return PriorSpec.parse(text)
    except ValueError as err:
        raise UsageError(str(err)) from None


def run(args) -> int:
    from ._design import SENSE, design
    from ._files import write_text_atomic
    from ._methods import Context, get_method
    from ._planes import parse_planes
    from ._robot_io import load_robot

    check_seed(args.seed)
    check_outputs([args.robot], [args.out], args.force)
    if not 1 <= args.configs <= 100_000:
        raise UsageError(f"--configs {args.configs}: give a number of configurations, 1 to 100000")
    if args.candidates is not None and not args.configs < args.candidates <= 200_000:
        raise UsageError(
            f"--candidates {args.candidates}: give more candidates than --configs "
            f"({args.configs}), at most 200000"
        )
    if not 0 <= args.steps <= 100_000:
        raise UsageError(f"--steps {args.steps}: give 0 to 100000 gradient steps")
    method = get_method(args.method)
    if args.plane and not method.planar:
        raise UsageError(f"--plane is for the plane methods; {args.method} touches no plane")
    try:
        planes = parse_planes(args.plane)
    except ValueError as err:
        raise UsageError(str(err)) from None
    prior = _prior(args.prior)
    robot = load_robot(args.robot)
    result = design(
        robot,
        method.name,
        args.configs,
        Context(planes=planes),
        criterion=args.criterion,
        n_candidates=args.candidates,
        seed=args.seed,
        steps=args.steps,
        prior=prior,
        quiet=args.quiet,
    )
    trace = result.trace_covariance
    lines = [
        f"jaxcal design: {DESIGN_NOTE}",
        f"robot {robot.name}, method {result.method}, {result.n_configs} configurations, "
        f"criterion {result.criterion} ({SENSE[result.criterion]}), seed {args.seed}",
        f"{result.criterion} = {result.value:.6g} (selection {result.pool_value:.6g}, "
        f"random median {result.random_value:.6g})",
        f"trace of the scaled covariance: {trace['design']:.6g}; random K, 2K, 3K: "
        f"{trace['random_1x']:.6g}, {trace['random_2x']:.6g}, {trace['random_3x']:.6g}",
    ]
    for plane_id, plane in sorted(result.planes.items()):
        lines.append(f"plane {plane_id}: {plane.describe()}")
    lines.append(f"command: {getattr(args, 'command_line', None) or 'jaxcal design'}")
    write_text_atomic(args.out, format_design(robot, result, "\n".join(lines)))
    if args.json:
        doc = result.to_json()
        doc.update(robot=str(args.robot), out=str(args.out), seed=args.seed)
        print_json(doc)
        return 0
    for line in lines[1:4]:
        print(line)
    multiple = trace["equivalent_random"]
    if math.isfinite(multiple):
        print(f"as precise (trace of the covariance) as {multiple:.2f} K random configurations")
    if result.max_gap is not None:
        print(f"largest distance to the plane (nominal robot): {result.max_gap:.2g} m")
    print(f"wrote {args.out} ({result.seconds['total']:.1f} s)")
    return 0
