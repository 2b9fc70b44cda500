"""The `jaxcal` command line (INTERFACE.md sections 5 and 7-13).

A user mistake prints one line ``jaxcal: error: ...`` on stderr and exits with status 2. A
calibration that ran but did not converge (or ended implausible) writes its outputs (with the
status in the report) and exits with status 1.

This module only reads options, calls the library and prints; the commands with more to them
live in their own modules (`_demo`, `_paper`, `_sweep`, ...), which share `_cli_common`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import numpy as np

from ._cli_common import (
    EXIT_NOT_CONVERGED,
    EXIT_USAGE,
    Parser,
    UsageError,
    check_outputs,
    check_seed,
    command_line,
    floats,
    names_list,
    positive,
    print_json,
    write_json,
)


def _planes(specs):
    from ._planes import parse_planes

    try:
        return parse_planes(specs)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _distances(specs) -> dict:
    """``--distance A,B,L`` values: {(A, B): L}."""
    out = {}
    for spec in specs or []:
        parts = spec.split(",")
        if len(parts) != 3:
            raise UsageError(f"--distance {spec!r}: give A,B,L (two point ids and metres)")
        try:
            a, b = int(parts[0]), int(parts[1])
            length = float(parts[2])
        except ValueError:
            raise UsageError(
                f"--distance {spec!r}: A and B are integer point ids, L a length in metres"
            ) from None
        if a == b:
            raise UsageError(f"--distance {spec!r}: a distance needs two different points")
        if not (math.isfinite(length) and length > 0):
            raise UsageError(f"--distance {spec!r}: the length must be positive (metres)")
        key = (min(a, b), max(a, b))
        if key in out:
            raise UsageError(f"--distance gives points {a} and {b} twice")
        out[key] = length
    return out


def _options_fit_methods(args, methods) -> None:
    """The method-specific options name a method in use: one the data do not have would be
    ignored, and the user would believe a plane, a known length or an anchor was applied."""
    used = ", ".join(methods)
    if getattr(args, "plane", None) and not any(_method(m).planar for m in methods):
        raise UsageError(f"--plane is for the plane methods; {used} touches no plane")
    if getattr(args, "distance", None) and "point" not in methods:
        raise UsageError(f"--distance is for point data (--method point); {used} has no point ids")
    if getattr(args, "anchor", None) is not None and "distance" not in methods:
        raise UsageError(f"--anchor is for the distance method; {used} has no anchor")


def _context(args, n_generic_planes: int = 1, methods=None):
    from ._methods import Context

    anchor = None
    if getattr(args, "anchor", None) is not None:
        values = floats(args.anchor, "--anchor", (3, 4))
        anchor = tuple(values + [0.0] * (4 - len(values)))
    context = Context(
        planes=_planes(getattr(args, "plane", None)),
        n_generic_planes=n_generic_planes,
        distances=_distances(getattr(args, "distance", None)),
        anchor=anchor,
        anchor_known=anchor is not None,
    )
    # Values are checked before the method: a malformed one is named as such.
    _options_fit_methods(args, methods or (args.method,))
    return context


def _method(name: str):
    from ._methods import get_method

    return get_method(name)


# ----------------------------------------------------------------------------- identifiable


def _analysis(robot, method, context, args, fixed=(), analyse=True):
    """(template problem, its structural identifiability) for ``method`` with every tool."""
    from ._calibrate import structural_identifiability
    from ._problem import Problem

    rng = np.random.default_rng(args.seed)
    term = method.template_term(robot, context, rng, tools=tuple(range(robot.structure.n_tools)))
    problem = Problem(robot.structure, (term,))
    if not analyse:
        return problem, None
    return problem, structural_identifiability(
        robot,
        problem,
        n_configs=args.configs,
        seed=args.seed,
        prefer=names_list(args.prefer),
        fixed=fixed,
    )


def cmd_identifiable(args) -> int:
    from ._priors import fixed_names
    from ._robot_io import load_robot

    check_seed(args.seed)
    if args.configs is not None and not 3 <= args.configs <= 1_000_000:
        raise UsageError("--configs must be between 3 and 1000000")
    if args.planes < 1:
        raise UsageError("--planes must be at least 1")
    robot = load_robot(args.robot)
    method = _method(args.method)
    context = _context(args, args.planes)
    template, _ = _analysis(robot, method, context, args, analyse=False)
    fixed = fixed_names(template.parameter_names, robot.parameter_names, args.free, args.fix)
    template, result = _analysis(robot, method, context, args, fixed)
    doc = result.to_json(args.method)
    points = None
    if not (args.free or args.fix or args.prefer):
        from ._calibrate import point_form_analysis

        points = point_form_analysis(
            robot, template, result, n_configs=args.configs, seed=args.seed
        )
    if points is not None:
        doc["tool_form"] = "point"
        doc["point_form"] = points.to_json(args.method)
    general = None
    if not (args.free or args.fix or args.prefer):
        from ._calibrate import SENSOR_KINDS, uses_general_base
        from ._robot import with_general_base

        if uses_general_base(robot, template.terms):
            general = _analysis(with_general_base(robot), method, context, args)[1]
            # Known planes see more through the general base only from four planes on
            # (`general_base_sees_more`); `calibrate` keeps the file's form otherwise.
            sensor = all(t.method in SENSOR_KINDS for t in template.terms)
            if sensor or general.rank > result.rank:
                doc["base_form"] = "general"
                doc["general_base"] = general.to_json(args.method)
            else:
                general = None
    frames = None
    if not (args.free or args.fix or args.prefer):
        from ._calibrate import singular_pose_tools
        from ._robot import with_xyzrpy_tools

        singular = singular_pose_tools(robot, template.terms)
        if singular:
            frames = _analysis(with_xyzrpy_tools(robot, singular), method, context, args)[1]
            doc["xyzrpy_tools"] = frames.to_json(args.method)
    scale_note = None
    if context.distances:
        plain = _analysis(robot, method, dataclasses.replace(context, distances={}), args, fixed)[1]
        doc["scale_identifiable"] = result.rank > plain.rank
        doc["rank_without_distances"] = plain.rank
        scale_note = (
            f"the known distances make the scale identifiable (rank {plain.rank} -> {result.rank})"
            if result.rank > plain.rank
            else "the known distances add no identifiable combination"
        )
    if args.json:
        print_json(doc)
        return 0
    print(
        f"{robot.name}: method {args.method}, {len(result.parameters)} parameters, "
        f"rank {result.rank}, condition number {result.condition_number:.3g}"
    )
    print(f"identifiable ({result.rank}): {', '.join(result.identifiable)}")
    print(
        f"non-identifiable ({len(result.non_identifiable)}): "
        f"{', '.join(result.non_identifiable) or '-'}"
    )
    if result.fixed:
        print(f"fixed by --free/--fix ({len(result.fixed)}): {', '.join(result.fixed)}")
    if result.no_effect:
        print(f"  of which without any effect: {', '.join(result.no_effect)}")
    for kept, relation in result.regrouping.items():
        if relation:
            terms = " ".join(
                f"{'+' if c >= 0 else '-'} {abs(c):.6g} {n}" for n, c in relation.items()
            )
            print(f"  {kept}_base = {kept} {terms}")
    kept_min, dropped_max = result.margin
    print(
        f"rank tolerance {result.rank_tol:g} on unit columns: smallest kept sine "
        f"{kept_min:.3g}, largest dropped {dropped_max:.3g}"
    )
    if scale_note:
        print(scale_note)
    if points is not None:
        print(
            "note: this polar tool form drops d and so cannot bring the point nearer the last "
            "axis than its nominal |d|; calibrate identifies the tool as its point (x, y, z in "
            f"frame n) and writes it back in this form. Point form: rank {points.rank}, "
            f"non-identifiable {', '.join(points.non_identifiable) or '-'}"
        )
    if general is not None:
        print(
            "note: this KK base puts joint 1's axis on z0, where no base parameter moves the "
            "axis sideways, so the world frame's registration (a sensor's, the known planes') "
            "is not representable; calibrate identifies the base as a general frame "
            "([base] xyz/rpy, the same transform) and writes it so. General base: rank "
            f"{general.rank}, non-identifiable {', '.join(general.non_identifiable) or '-'}"
        )
    if frames is not None:
        print(
            "note: this KK tool frame lies on the last joint's axis, where nothing tilts it "
            "about y_n or moves it along y_n, which pose data see; calibrate also fits the "
            "tools as xyz/rpy frames in frame n and keeps them where the data need them. "
            f"xyz/rpy tools: rank {frames.rank}, non-identifiable "
            f"{', '.join(frames.non_identifiable) or '-'}"
        )
    return 0


# ----------------------------------------------------------------------------- calibrate


def _parse_extra(spec: str) -> tuple[str, str, float, str | None]:
    """``METHOD:FILE[:WEIGHT][:tool=NAME]`` for --add."""
    parts = spec.split(":")
    tool = None
    if len(parts) > 2 and parts[-1].startswith("tool="):
        tool = parts.pop()[len("tool=") :]
        if not tool:
            raise UsageError(f"--add {spec!r}: tool= needs a tool name of the robot file")
    if len(parts) not in (2, 3):
        raise UsageError(
            f"--add {spec!r}: give METHOD:FILE, METHOD:FILE:WEIGHT, or either with :tool=NAME"
        )
    weight = 1.0
    if len(parts) == 3:
        weight = floats(parts[2], "--add weight", (1,))[0]
        if weight <= 0:
            raise UsageError(f"--add {spec!r}: the weight must be positive")
    return parts[0], parts[1], weight, tool


def _load_terms(args, robot, method_names_files, context):
    """Terms of the data files [(method, path, weight, tool)] (tool: the rows' tool where the
    file names none, None for the first); problems found in the data (not the options) name
    the file."""
    from ._data import load_data

    terms = []
    for name, path, weight, tool in method_names_files:
        method = _method(name)
        dataset = load_data(
            path, robot, name, args.joint_unit, check_joints=not args.no_joint_check, tool=tool
        )
        try:
            terms.append(method.build_term(robot, dataset, context, weight))
        except UsageError:
            raise
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
    return terms


def _prior(args):
    from ._priors import PriorSpec

    if args.prior is None:  # an empty --prior '' is an error of its own (PriorSpec.parse)
        return None
    try:
        return PriorSpec.parse(args.prior)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _plausibility(args):
    from ._priors import Plausibility

    try:
        return Plausibility.parse(args.plausible)
    except ValueError as err:
        raise UsageError(str(err)) from None


def cmd_calibrate(args) -> int:
    from ._calibrate import calibrate
    from ._files import json_safe
    from ._robot_io import load_robot, save_robot
    from ._solvers import SolverOptions
    from ._validate import holdout_rows, validate

    check_seed(args.seed)
    positive(args.weight, "--weight")
    if args.noise is not None:
        positive(args.noise, "--noise")
    extras = [_parse_extra(s) for s in (args.add or [])]
    for name, *_ in extras:
        _method(name)
    inputs = [args.robot, args.data] + [e[1] for e in extras]
    check_outputs(inputs, [args.out, args.report, getattr(args, "html", None)], args.force)
    if args.max_iterations < 1:
        raise UsageError("--max-iterations must be at least 1")
    prior = _prior(args)
    plausible = _plausibility(args)
    robot = load_robot(args.robot)
    context = _context(args, methods=[args.method] + [e[0] for e in extras])
    sources = [(args.method, args.data, args.weight, args.tool)] + extras
    terms = _load_terms(args, robot, sources, context)
    held = None
    # Per term, the data file's row of each configuration fitted (for naming outliers).
    fitted_rows = [np.arange(t.n_configs) for t in terms]
    if args.holdout is not None:
        rng = np.random.default_rng(args.seed)
        splits = holdout_rows(terms, args.holdout, rng)
        fitted_rows = [kept for kept, _ in splits]
        held_rows = [out for _, out in splits]
        held = [t.subset(out) for t, (_, out) in zip(terms, splits, strict=True)]
        terms = [t.subset(kept) for t, (kept, _) in zip(terms, splits, strict=True)]
    options = SolverOptions(max_iterations=args.max_iterations)
    result = calibrate(
        robot,
        terms,
        solver=args.solver,
        options=options,
        prefer=names_list(args.prefer),
        seed=args.seed,
        loss=args.loss,
        allow_weak_data=args.allow_weak_data,
        free=args.free,
        fix=args.fix,
        prior=prior,
        noise=args.noise,
        plausible=plausible,
        strategy=args.strategy,
        outliers=args.outliers,
    )
    method_label = "+".join([args.method] + [e[0] for e in extras])
    report = result.report(method_label)
    for entry in report["rejected"]:
        entry["file"] = str(sources[entry["term"]][1])
        entry["row"] = int(fitted_rows[entry["term"]][entry["configuration"]])
    if held is not None:
        unknowns, _ = result.problem.split(np.asarray(result.x))
        check = validate(result.robot, held, unknowns=[np.asarray(u) for u in unknowns])
        # The nominal robot in the calibrated robot's form (the same transforms): its
        # residual program is the one just compiled for the check above.
        before = validate(result.nominal, held, unknowns=None)
        report["holdout"] = {
            "fraction": args.holdout,
            "seed": args.seed,
            "n_configs": check["n_configs"],
            "mean": check["mean"],
            "rms": check["rms"],
            "median": check["median"],
            "p95": check["p95"],
            "max": check["max"],
            "nominal_mean": before["mean"],
            "nominal_rms": before["rms"],
            # Held-out rows the calibrated robot misses grossly (`validate`'s outliers): still
            # counted above, named so that a mislabeled row is not read as a bad calibration.
            "outliers": [
                {
                    "file": str(sources[o["term"]][1]),
                    "row": int(held_rows[o["term"]][o["configuration"]]),
                    "size": o["size"],
                }
                for o in check["outliers"]
            ],  # fmt: skip
        }
    report["robot"] = str(args.robot)
    report["data"] = [str(p) for p in inputs[1:]]
    report["calibrated_robot"] = str(args.out)
    report["command"] = getattr(args, "command_line", None)
    from . import __version__

    report["version"] = __version__
    save_robot(result.robot, args.out)
    if args.report:
        write_json(args.report, report)
    if getattr(args, "html", None):
        from ._report_cli import write_calibration_html

        write_calibration_html(json_safe(report), args.html, report["command"] or "")
    _print_calibration(result, report)
    if not result.converged:
        print(f"jaxcal: warning: {result.message}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def _print_calibration(result, report) -> None:
    print(
        f"{report['method']} / {report['solver']}: {report['status']} after "
        f"{report['iterations']} iterations; {report['n_configs']} configurations, "
        f"{report['n_rows']} rows, rank {report['rank']}, "
        f"condition {report['condition_number']:.3g}"
    )
    noise = report.get("noise")
    noise_text = (
        f"noise {noise:.3g} ({report['noise_source']})"
        if noise is not None and report.get("noise_source") != "residuals"
        else f"sigma {report['sigma']:.3g}"
    )
    print(f"residual RMS {report['rms_before']:.6g} -> {report['rms_after']:.6g} ({noise_text})")
    if "holdout" in report:
        h = report["holdout"]
        print(
            f"held out {h['n_configs']} configurations: mean {h['nominal_mean']:.6g} -> "
            f"{h['mean']:.6g}, rms {h['nominal_rms']:.6g} -> {h['rms']:.6g}, "
            f"max {h['max']:.6g}"
        )
        if h.get("outliers"):
            rows = ", ".join(f"{o['file']} data row {o['row']}" for o in h["outliers"][:12])
            print(
                f"warning: {len(h['outliers'])} held-out configuration(s) are gross outliers "
                f"of the calibrated robot ({rows}), counted in the figures above: check them"
            )
    has_prior = any("prior_std" in e for e in report["identified"].values())
    header = f"{'parameter':>14} {'nominal':>14} {'estimate':>14} {'std':>11} {'std %':>8}"
    print(header + (f" {'prior':>10} {'data':>5}" if has_prior else ""))
    for name, entry in report["identified"].items():
        rel = entry["relative_std_percent"]
        rel_text = f"{rel:8.3g}" if rel is not None and math.isfinite(rel) else "       -"
        line = (
            f"{name:>14} {entry['nominal']:14.8g} {entry['estimate']:14.8g} "
            f"{entry['std']:11.3g} {rel_text}"
        )
        if "prior_std" in entry:
            line += f" {entry['prior_std']:10.3g} {entry['data_share']:5.2f}"
        print(line)
    if report["non_identifiable"]:
        print(f"non-identifiable (kept at nominal): {', '.join(report['non_identifiable'])}")
    if report.get("base_form") == "general":
        from ._calibrate import GENERAL_BASE_NOTE

        print(f"note: {GENERAL_BASE_NOTE}; the calibrated file has that base")
    if report.get("tool_form") == "xyzrpy":
        from ._calibrate import XYZRPY_TOOL_NOTE

        print(f"note: {XYZRPY_TOOL_NOTE}; the calibrated file has those tools ([tool] xyz/rpy)")
    if report.get("fixed"):
        print(f"fixed (--free/--fix): {', '.join(report['fixed'])}")
    for plane in report["planes"]:
        kind = "known" if plane["known"] else "identified"
        if plane["a"] is not None:
            print(
                f"plane {plane['id']} ({kind}): a={plane['a']:.10g} b={plane['b']:.10g} "
                f"c={plane['c']:.10g}"
            )
        else:
            n = plane["normal"]
            print(
                f"plane {plane['id']} ({kind}): normal=({n[0]:.8g}, {n[1]:.8g}, {n[2]:.8g}) "
                f"offset={plane['offset']:.10g}"
            )
    for anchor in report.get("anchors", []):
        print(
            f"anchor ({'known' if anchor['known'] else 'identified'}): "
            f"({anchor['x']:.6g}, {anchor['y']:.6g}, {anchor['z']:.6g}), "
            f"offset {anchor['offset']:.6g}"
        )
    if report["downweighted"]:
        rows = ", ".join(
            f"{d['configuration']} ({d['weight']:.2g})" for d in report["downweighted"][:20]
        )
        more = len(report["downweighted"]) - 20
        print(
            f"{report['loss']} loss down-weighted {len(report['downweighted'])} "
            f"configuration(s): {rows}{f' and {more} more' if more > 0 else ''}"
        )
    if report.get("rejected"):
        print(f"warning: {_rejected_line(report['rejected'])}")
    if report["flagged"]:
        print(
            f"warning: relative standard deviation above 50% for "
            f"{', '.join(report['flagged'])} (poorly determined by these data)"
        )
    from ._calibrate import TOOL_SCORE_SCREEN

    tilt = report.get("held_tool_tilt_score")
    if tilt is not None and tilt > TOOL_SCORE_SCREEN:
        print(
            f"warning: the pose data ask for a tool tilt about y_n or a shift along y_n "
            f"(score {tilt:.3g}, over {TOOL_SCORE_SCREEN:g}) that the file's KK tool on the "
            "last joint's axis cannot take; --prior, --free, --fix or --prefer name its "
            "parameters, so its form was kept: leave them out to let calibrate fit the tool "
            "as an xyz/rpy frame"
        )


def _rejected_line(rejected: list[dict]) -> str:
    """One line on the rejected gross outliers: which rows of which file, how far off, the
    fix."""
    by_file: dict[str, list[dict]] = {}
    for entry in rejected:
        by_file.setdefault(entry["file"], []).append(entry)
    parts = []
    for path, entries in by_file.items():
        rows = ", ".join(
            str(e["row"]) + (f" (id {e['label']})" if e["label"] is not None else "")
            for e in entries[:12]
        )
        more = f" and {len(entries) - 12} more" if len(entries) > 12 else ""
        sizes = [e["size"] for e in entries]
        parts.append(
            f"{path} data rows {rows}{more}, {min(sizes):.3g}-{max(sizes):.3g} m off "
            f"(median {entries[0]['median']:.3g})"
        )
    return (
        f"{len(rejected)} gross outlier(s) left out of the fit (residual above 8 x the "
        f"median; data rows counted from 0 after the header): {'; '.join(parts)}. Check those "
        "rows (a point or plane id mislabeled, a bad reading), or pass --outliers keep to "
        "fit them"
    )


# ----------------------------------------------------------------------------- validate


def cmd_validate(args) -> int:
    from ._robot_io import load_robot
    from ._validate import validate

    robot = load_robot(args.robot)
    context = _context(args)
    terms = _load_terms(args, robot, [(args.method, args.data, 1.0, args.tool)], context)
    doc = validate(robot, terms, method=args.method)
    doc["robot"] = str(args.robot)
    doc["data"] = str(args.data)
    if args.json:
        print_json({k: v for k, v in doc.items() if k != "sizes" or args.sizes})
        return 0
    print(
        f"{robot.name} on {args.data} ({args.method}, {doc['n_configs']} configurations): "
        f"mean {doc['mean']:.6g} m, rms {doc['rms']:.6g}, median {doc['median']:.6g}, "
        f"p95 {doc['p95']:.6g}, max {doc['max']:.6g}"
    )
    if "orientation_rms" in doc:
        print(
            f"orientation: rms {doc['orientation_rms']:.6g} rad, max {doc['orientation_max']:.6g}"
        )
    for tool, entry in doc.get("by_tool", {}).items():
        print(f"  tool {tool}: {entry['n_configs']} rows, mean {entry['mean']:.6g} m")
    for pair in doc["point_distances"]:
        print(
            f"  points {pair['a']}-{pair['b']}: {pair['distance']:.6g} m "
            f"(known {pair['known']:.6g}, error {pair['error']:+.3g})"
        )
    if doc["outliers"]:
        rows = ", ".join(str(o["configuration"]) for o in doc["outliers"][:12])
        more = len(doc["outliers"]) - 12
        sizes = [o["size"] for o in doc["outliers"]]
        print(
            f"warning: {len(sizes)} configuration(s) of these data are gross outliers "
            f"({rows}{f' and {more} more' if more > 0 else ''}, counted from 0: "
            f"{min(sizes):.3g}-{max(sizes):.3g} m off where the median is "
            f"{doc['outliers'][0]['median']:.3g}; about each point's median for point data), "
            "and the figures above count them: check those rows (a point or plane id "
            "mislabeled, a bad reading)"
        )
    return 0


# ----------------------------------------------------------------------------- simulate


def _patches(specs, planes: dict) -> dict:
    """``--patch ID:x,y,z,radius[,tilt]`` values: plane id -> (centre, radius, tilt rad), one
    for every plane given with --plane."""
    out = {}
    for spec in specs or []:
        plane_id, sep, rest = spec.partition(":")
        if not sep or not plane_id.strip().lstrip("-").isdigit():
            raise UsageError(f"--patch {spec!r}: give ID:x,y,z,radius[,tilt] (ID a plane id)")
        values = floats(rest, "--patch", (4, 5))
        plane_id = int(plane_id)
        if plane_id not in planes:
            raise UsageError(f"--patch {spec!r}: no plane {plane_id} given with --plane")
        if plane_id in out:
            raise UsageError(f"--patch gives plane {plane_id} twice")
        radius, tilt = values[3], values[4] if len(values) == 5 else 35.0
        if not (math.isfinite(radius) and radius > 0):
            raise UsageError(f"--patch {spec!r}: the radius must be positive (metres)")
        if not 0 < tilt <= 90:
            raise UsageError(f"--patch {spec!r}: the tilt must be in (0, 90] degrees")
        out[plane_id] = (values[:3], radius, math.radians(tilt))
    missing = sorted(set(planes) - set(out))
    if out and missing:
        raise UsageError(f"--patch: give a patch for every plane (missing plane {missing[0]})")
    return out


def _patch_data(real, method: str, planes: dict, patches: dict, n: int, rng, noise, tools):
    """Plane touches of each patch (`patch_touches`), the configurations spread evenly over
    the planes."""
    from ._data import Dataset
    from ._simulate import patch_touches

    if tools is not None and len(tools) > 1:
        raise UsageError("--patch takes the first tool only; give --tools NAME")
    tool = tools[0] if tools else None
    if tool not in (None, 0):
        raise UsageError("--patch measures with the first tool; reorder the [[tool]] tables")
    ids = sorted(planes)
    counts = [n // len(ids) + (k < n % len(ids)) for k in range(len(ids))]
    joints, labels = [], []
    for plane_id, count in zip(ids, counts, strict=True):
        if count == 0:
            continue
        centre, radius, tilt = patches[plane_id]
        joints.append(
            patch_touches(real, planes[plane_id], centre, radius, count, rng, noise, tilt)
        )
        labels.append(np.full(count, plane_id))
    order = rng.permutation(n)
    joints, labels = np.concatenate(joints)[order], np.concatenate(labels)[order]
    return Dataset(method, joints, np.zeros((n, 0)), labels, None)


def cmd_simulate(args) -> int:
    from ._data import save_data
    from ._robot_io import load_robot, save_robot
    from ._simulate import ErrorScale, Noise, perturb, simulate_data

    method = _method(args.method)
    check_outputs([args.robot], [args.out, args.truth], args.force)
    check_seed(args.seed)
    if not 1 <= args.configs <= 1_000_000:
        raise UsageError("--configs must be between 1 and 1000000")
    if args.group_size < 2:
        raise UsageError("--group-size must be at least 2 (configurations per common point)")
    if not (math.isfinite(args.joint_noise) and args.joint_noise >= 0):
        raise UsageError(
            f"--joint-noise {args.joint_noise} is negative or not finite; give a number >= 0"
        )
    robot = load_robot(args.robot)
    scale_values = floats(args.error_scale, "--error-scale", (1, 2, 3))
    length = scale_values[0]
    angle = scale_values[1] if len(scale_values) > 1 else length
    gain = scale_values[2] if len(scale_values) > 2 else angle
    noise_values = floats(args.noise, "--noise", (1, 2))
    if min(scale_values + noise_values + [args.joint_noise]) < 0:
        raise UsageError("error scales and noise levels must not be negative")
    noise = Noise(
        sensor=noise_values[0],
        orientation=noise_values[1] if len(noise_values) > 1 else 0.0,
        joints=args.joint_noise,
    )
    tools = None
    if args.tools is not None:
        tools = [robot.structure.tool_index(t) for t in names_list(args.tools, "--tools")]
    elif robot.structure.n_tools > 1:
        tools = list(range(robot.structure.n_tools))
    context = _context(args)
    if args.patch and not method.planar:
        raise UsageError(f"--patch is for the plane methods; {args.method} touches no plane")
    if args.patch and not context.planes:
        raise UsageError("--patch needs the planes it lies on: give --plane ID:... for each")
    patches = _patches(args.patch, context.planes)
    rng = np.random.default_rng(args.seed)
    real = perturb(robot, ErrorScale(length, angle, gain), rng)
    if patches:
        dataset = _patch_data(
            real, method.name, context.planes, patches, args.configs, rng, noise, tools
        )
        planes = context.planes
    else:
        dataset, planes = simulate_data(
            real,
            robot,
            method.name,
            args.configs,
            rng,
            noise,
            context.planes,
            group_size=args.group_size,
            tools=tools,
            anchor=context.anchor,
        )
    lines = [
        f"jaxcal simulate: method {args.method}, {dataset.n_configs} rows, seed {args.seed}",
        f"error scale {length} m, {angle} rad, {gain}; noise sensor {noise.sensor}, "
        f"orientation {noise.orientation}, joints {noise.joints}",
    ]
    for p, plane in sorted(planes.items()):
        lines.append(f"plane {p}: {plane.describe()}")
        if p in patches:
            centre, radius, tilt = patches[p]
            lines.append(
                f"  touched within {radius} m of {centre}, the tool within "
                f"{math.degrees(tilt):.0f} deg of the normal"
            )
    save_data(
        args.out,
        robot,
        args.method,
        dataset.joints,
        dataset.targets,
        dataset.ids,
        comment="\n".join(lines),
        tools=dataset.tools,
    )
    save_robot(real, args.truth)
    for line in lines:
        print(line)
    print(f"wrote {args.out} and {args.truth}")
    return 0


# ----------------------------------------------------------------------------- main


def _plane_option(parser):
    parser.add_argument(
        "--plane",
        action="append",
        metavar="[ID:]a,b,c|nx,ny,nz,d",
        help="plane a x + b y + c z + 1 = 0, or n . x = d; repeat for several planes "
        "(write --plane=... when a value is negative)",
    )


def _length_options(parser):
    parser.add_argument(
        "--distance",
        action="append",
        metavar="A,B,L",
        help="point method: points A and B are L metres apart (repeatable)",
    )
    parser.add_argument(
        "--anchor",
        metavar="x,y,z[,offset]",
        help="distance method: the anchor (and length offset) are known",
    )


def _free_options(parser):
    parser.add_argument("--free", help="patterns of the parameters that may move (theta*,d7)")
    parser.add_argument("--fix", help="patterns of the parameters held at their file values")


def _data_options(parser):
    parser.add_argument("--joint-unit", choices=("rad", "deg"), default="rad")
    parser.add_argument(
        "--no-joint-check",
        action="store_true",
        help="accept joint readings outside the robot's ranges / beyond 4 pi",
    )
    parser.add_argument(
        "--tool",
        metavar="NAME",
        help="the tool of the data rows without a tool column (default: the first tool)",
    )


def make_parser() -> Parser:
    from ._methods import METHOD_NAMES

    parser = Parser(prog="jaxcal", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=Parser)

    p = sub.add_parser("identifiable", help="identifiable (base) parameters of a method")
    p.add_argument("robot")
    p.add_argument("--method", required=True, choices=METHOD_NAMES)
    p.add_argument(
        "--configs",
        type=int,
        default=None,
        help="random configurations (default: max(60, 2 (n_params + 6)))",
    )
    p.add_argument("--seed", type=int, default=0)
    _plane_option(p)
    p.add_argument(
        "--planes",
        type=int,
        default=1,
        help="number of generic planes when --plane is not given (default 1)",
    )
    p.add_argument("--prefer", help="comma-separated names to keep in preference")
    _free_options(p)
    _length_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_identifiable)

    p = sub.add_parser("calibrate", help="identify the robot from data")
    p.add_argument("robot")
    p.add_argument("data")
    p.add_argument("--method", required=True, choices=METHOD_NAMES)
    _plane_option(p)
    p.add_argument("--solver", choices=("lm", "gn"), default="lm")
    p.add_argument("--out", required=True, help="calibrated robot file to write")
    p.add_argument("--report", help="JSON report to write")
    p.add_argument("--html", help="HTML report to write (one self-contained page)")
    _data_options(p)
    p.add_argument("--prefer", help="comma-separated names to keep in preference")
    _free_options(p)
    _length_options(p)
    p.add_argument(
        "--prior",
        metavar="length=S[,angle=S][,gain=S]",
        help="prior std of the deviations from nominal (m, rad); adds to the file's [prior]",
    )
    p.add_argument("--noise", type=float, help="std of one measurement row (m; rad)")
    p.add_argument(
        "--plausible",
        metavar="off|length=L,angle=A",
        help="bounds on the parameter changes (default 5 prior sigmas, or 0.05 m / 0.1 rad)",
    )
    p.add_argument(
        "--holdout", type=float, help="fraction of the configurations kept out and scored"
    )
    p.add_argument(
        "--add",
        action="append",
        metavar="METHOD:FILE[:WEIGHT][:tool=NAME]",
        help="more data (repeatable), e.g. position:pos.csv:10; tool=NAME: its rows' tool "
        "where the file has no tool column",
    )
    p.add_argument("--weight", type=float, default=1.0, help="weight of the main data")
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument(
        "--strategy",
        choices=("robust", "plain"),
        default="robust",
        help="robust (default): for planar data with --solver lm, a wide-basin search when "
        "the plain solve's fit is not plausible; plain: LM / GN over the base set from the "
        "nominal robot only",
    )
    p.add_argument(
        "--loss",
        choices=("linear", "huber", "cauchy"),
        default="linear",
        help="robust loss against outliers (default linear: least squares)",
    )
    p.add_argument(
        "--outliers",
        choices=("reject", "keep"),
        default="reject",
        help="reject (default): configurations whose residual after the fit exceeds 8 x "
        "the median of their data (a mislabeled point, a misread touch) are left out and the "
        "fit redone, at most 10%% of each data set; keep: fit every row",
    )
    p.add_argument(
        "--allow-weak-data",
        action="store_true",
        help="solve even if the data do not excite every identifiable parameter",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the identifiability analysis and hold-out"
    )
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.set_defaults(run=cmd_calibrate)

    p = sub.add_parser("validate", help="how well a robot explains data (nothing fitted)")
    p.add_argument("robot")
    p.add_argument("data")
    p.add_argument("--method", required=True, choices=METHOD_NAMES)
    _plane_option(p)
    _length_options(p)
    _data_options(p)
    p.add_argument("--json", action="store_true")
    p.add_argument("--sizes", action="store_true", help="with --json: per-configuration sizes")
    p.set_defaults(run=cmd_validate)

    p = sub.add_parser("simulate", help="data from a perturbed ('real') robot")
    p.add_argument("robot")
    p.add_argument("--method", required=True, choices=METHOD_NAMES)
    p.add_argument("--configs", type=int, required=True)
    p.add_argument("--out", required=True, help="data file to write")
    p.add_argument("--truth", required=True, help="robot file of the real robot to write")
    p.add_argument(
        "--error-scale",
        default="0.001",
        help="parameter error std: LENGTH[,ANGLE[,GAIN]] in m, rad (default 0.001)",
    )
    p.add_argument(
        "--noise",
        default="0",
        help="sensor noise std: m per axis or probe distance [,rad for pose]",
    )
    p.add_argument("--joint-noise", type=float, default=0.0, help="encoder noise std (rad)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--group-size", type=int, default=5, help="configurations per common point (point method)"
    )
    p.add_argument("--tools", help="tools to measure with (names; default all)")
    _plane_option(p)
    p.add_argument(
        "--patch",
        action="append",
        metavar="ID:x,y,z,radius[,tilt]",
        help="plane methods: touches of plane ID land within radius m of x,y,z (on the plane), "
        "the tool within tilt deg (default 35) of the plane's normal, as a probe touches a "
        "table; give one for every plane",
    )
    p.add_argument("--anchor", metavar="x,y,z[,offset]", help="distance method: the anchor")
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.set_defaults(run=cmd_simulate)

    from . import _demo, _design_cli, _paper, _report_cli, _sweep, _urdf_cli

    _demo.add_command(sub)
    _design_cli.add_command(sub)
    _sweep.add_command(sub)
    _paper.add_command(sub)
    _report_cli.add_report_command(sub)
    _urdf_cli.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ._runtime import configure_runtime

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            raise UsageError(
                "no command; use one of identifiable, calibrate, validate, simulate, demo, "
                "paper-example, sweep, report, import-urdf, export-urdf, import-dh "
                "(jaxcal --help)"
            )
        configure_runtime()
        args.command_line = command_line(argv)
        return int(args.run(args) or 0)
    except ValueError as err:  # includes UsageError: a user mistake, one line
        message = " ".join(str(err).split())
        print(f"jaxcal: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("jaxcal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
