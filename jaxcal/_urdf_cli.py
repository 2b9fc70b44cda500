"""The URDF and DH commands of the command line (INTERFACE.md section 11): `import-urdf`,
`export-urdf` and `import-dh`. Glue only: the work is in `_urdf` and `_dh`; conventions as in
`cli` (one-line errors, inputs never overwritten, existing outputs replaced only with --force,
atomic writes)."""

from __future__ import annotations

import json
from pathlib import Path


def add_commands(sub) -> None:
    """Register the three commands on ``sub`` (the `jaxcal` subparsers)."""
    p = sub.add_parser("import-urdf", help="a robot file from a URDF chain (base to tip link)")
    p.add_argument("urdf", help="URDF file")
    p.add_argument("--base", required=True, help="base link: its frame is the world frame")
    p.add_argument("--tip", required=True, help="tip link: its frame is the tool frame")
    p.add_argument(
        "--point",
        default="0,0,0",
        metavar="x,y,z",
        help="terminal point in tip link coordinates, m (default 0,0,0; write --point=... "
        "when a value is negative)",
    )
    p.add_argument("--angle-unit", choices=("rad", "deg"), default="rad", help="of the file")
    p.add_argument("--out", required=True, help="robot file to write")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.set_defaults(run=cmd_import_urdf)

    p = sub.add_parser("export-urdf", help="the original URDF on the calibrated geometry")
    p.add_argument("robot", help="calibrated robot file with the [urdf] table of import-urdf")
    p.add_argument("--urdf", required=True, help="the URDF the robot was imported from")
    p.add_argument("--out", required=True, help="URDF file to write")
    p.add_argument(
        "--tool-link",
        default="calibrated_tool",
        help="name of the new link at the calibrated terminal frame (default calibrated_tool)",
    )
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.set_defaults(run=cmd_export_urdf)

    p = sub.add_parser("import-dh", help="a robot file from a DH table (CSV)")
    p.add_argument("table", help="CSV with the header type,a,alpha,d,theta")
    p.add_argument(
        "--convention",
        required=True,
        choices=("dh", "mdh"),
        help="dh: Rz(theta) Tz(d) Tx(a) Rx(alpha); mdh (Craig): Rx(alpha) Tx(a) Rz(theta) Tz(d)",
    )
    p.add_argument(
        "--angle-unit", choices=("rad", "deg"), default="rad", help="of the table and the file"
    )
    p.add_argument("--out", required=True, help="robot file to write")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.set_defaults(run=cmd_import_dh)


def cmd_import_urdf(args) -> int:
    from ._cli_common import check_outputs, floats
    from ._robot_io import save_robot
    from ._urdf import FK_TOL, import_urdf

    point = floats(args.point, "--point", (3,))
    check_outputs([args.urdf], [args.out], args.force)
    result = import_urdf(args.urdf, args.base, args.tip, point, args.angle_unit)
    save_robot(result.robot, args.out)
    chain = result.chain
    fixed = len(chain.joints) - chain.n_joints
    print(
        f"{args.urdf}: {chain.base} -> {chain.tip}, {chain.n_joints} joints "
        f"({', '.join(j.name for j in chain.moving)}), {fixed} fixed joint(s) folded in"
    )
    beta = result.beta_joints
    print(
        "beta (axes less than 45 deg from the one before): "
        + (", ".join(f"{j} ({chain.moving[j - 1].name})" for j in beta) if beta else "none")
    )
    print(
        f"FK check at {result.n_configs} configurations: terminal point "
        f"{result.point_error:.2g} m, tool orientation {result.orientation_error:.2g} rad "
        f"(limit {FK_TOL:g})"
    )
    print(f"wrote {args.out}")
    return 0


def gains_path(out: str) -> Path:
    """``NEW.urdf`` -> ``NEW.gains.yaml`` (beside the exported URDF)."""
    return Path(out).with_suffix(".gains.yaml")


def gains_yaml(gains: dict[str, float], robot_path: str) -> str:
    lines = [
        f"# Joint gain errors k of {robot_path} (jaxcal export-urdf). URDF joints cannot hold",
        "# them: a joint turns (1 + k) times its reading, so give the exported URDF the joint",
        "# value (1 + k) * reading.",
    ]
    # JSON strings are valid YAML double-quoted scalars, whatever the joint name holds
    lines += [f"{json.dumps(name)}: {k!r}" for name, k in gains.items()]
    return "\n".join(lines) + "\n"


def cmd_export_urdf(args) -> int:
    from ._cli_common import check_outputs
    from ._files import write_bytes_atomic, write_text_atomic
    from ._robot_io import load_robot
    from ._urdf import FK_TOL, export_urdf, read_urdf

    check_outputs([args.robot, args.urdf], [args.out], args.force)
    robot = load_robot(args.robot)
    gains_file = str(gains_path(args.out)) if robot.structure.gains else None
    check_outputs([args.robot, args.urdf], [args.out, gains_file], args.force)
    result = export_urdf(robot, read_urdf(args.urdf), args.tool_link, source=args.robot)
    write_bytes_atomic(args.out, result.data)
    print(
        f"{args.out}: origins of {len(result.rewritten)} joints rewritten "
        f"({', '.join(result.rewritten)}); new link(s) {', '.join(result.tool_links)} at the "
        "calibrated terminal frame; everything else unchanged"
    )
    print(
        f"FK check at {result.n_configs} configurations, every chain link and the tool link: "
        f"{result.position_error:.2g} m, {result.orientation_error:.2g} rad (limit {FK_TOL:g})"
    )
    if gains_file:
        write_text_atomic(gains_file, gains_yaml(result.gains, args.robot))
        print("joint gain errors k (not in the URDF; exported with k = 0):")
        for name, k in result.gains.items():
            print(f"  {name}: {k:.6g}")
        print(f"wrote {args.out} and {gains_file}")
    else:
        print(f"wrote {args.out}")
    return 0


def cmd_import_dh(args) -> int:
    from ._cli_common import check_outputs
    from ._dh import import_dh
    from ._robot_io import save_robot

    check_outputs([args.table], [args.out], args.force)
    robot, position, angle = import_dh(args.table, args.convention, args.angle_unit)
    save_robot(robot, args.out)
    frame = "DH frame n" if args.convention == "dh" else "Craig's frame n (tool = identity)"
    print(
        f"{args.table}: {robot.n_joints} joints, {args.convention} convention; world = frame 0, "
        f"terminal frame = {frame}"
    )
    print(f"FK check against the DH product: {position:.2g} m, {angle:.2g} rad")
    print(f"wrote {args.out}")
    return 0
