"""`jaxcal paper-example`: Section IV of the planar paper, computed.

For the PUMA 560 with an arbitrary base location and an arbitrary terminal point, the
non-identifiable parameters of (i) classical calibration with position measurements, (ii) the
point method of reference [7], (iii) the known-plane method and (iv) the unknown-plane method,
each from the rank analysis of W at random configurations satisfying the method's constraint.
"""

from __future__ import annotations

from pathlib import Path

from ._bundled import bundled_robot_path
from ._cli_common import print_json

METHODS = ("position", "point", "plane-known", "plane-unknown")


def default_robot_path() -> Path:
    return bundled_robot_path("puma560")


def analyse_methods(robot, seed: int = 0) -> dict:
    """method -> Identifiability, for the four methods of Section IV."""
    import numpy as np

    from ._calibrate import structural_identifiability
    from ._methods import Context, get_method
    from ._problem import Problem

    results = {}
    for name in METHODS:
        rng = np.random.default_rng(seed)
        term = get_method(name).template_term(robot, Context(), rng)
        problem = Problem(robot.structure, (term,))
        results[name] = structural_identifiability(robot, problem, seed=seed)
    return results


def add_command(sub) -> None:
    p = sub.add_parser("paper-example", help="the paper's Section IV identifiability example")
    p.add_argument("--robot", default=None, help="robot file (default: the bundled PUMA 560)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=run)


# Column labels of the table, in the paper's words.
LABELS = {
    "position": "classical, position",
    "point": "point method [7]",
    "plane-known": "known plane",
    "plane-unknown": "unknown plane",
}


def run(args) -> int:
    from ._robot_io import load_robot

    path = Path(args.robot) if args.robot else default_robot_path()
    robot = load_robot(path)
    results = analyse_methods(robot, args.seed)
    if args.json:
        print_json({method: results[method].to_json(method) for method in METHODS})
        return 0
    names = robot.parameter_names
    print(
        f"{robot.name} ({path.name}): {len(names)} robot parameters; non-identifiable "
        "parameters by method (x), from QR of W at random configurations"
    )
    labels = [LABELS[m] for m in METHODS]
    header = f"{'parameter':>10} " + " ".join(f"{label:>18}" for label in labels)
    print(header)
    for name in names:
        marks = " ".join(
            f"{'x' if name in results[m].non_identifiable else '.':>18}" for m in METHODS
        )
        if "x" in marks:
            print(f"{name:>10} {marks}")
    counts = " ".join(
        f"{sum(n in results[m].non_identifiable for n in names):>18}" for m in METHODS
    )
    print(f"{'count':>10} {counts}")
    ranks = " ".join(f"{results[m].rank:>18}" for m in METHODS)
    print(f"{'rank':>10} {ranks}")
    plane = results["plane-unknown"]
    coefficients = [n for n in plane.parameters if n.startswith("plane")]
    status = "identifiable" if all(c in plane.identifiable for c in coefficients) else "NOT all"
    print(f"unknown plane coefficients {', '.join(coefficients)}: {status}")
    for method, label in zip(METHODS, labels, strict=True):
        relations = [(k, v) for k, v in results[method].regrouping.items() if v]
        print(f"\n{label}: regrouping (base value = own value + coefficient x dropped)")
        for kept, relation in relations:
            text = " ".join(
                f"{'+' if c >= 0 else '-'} {abs(c):.6g} {n}" for n, c in relation.items()
            )
            print(f"  {kept} {text}")
        no_effect = results[method].no_effect
        if no_effect:
            print(f"  no effect at all: {', '.join(no_effect)}")
    return 0
