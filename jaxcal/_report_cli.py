"""`jaxcal report` and `calibrate --html` (INTERFACE.md section 13): the command-line side of
`jaxcal._html`, kept out of `cli.py` so the pages can grow without touching the core commands.

Same rules as the rest of the CLI: a user mistake raises ValueError (one line
``jaxcal: error: ...``, exit status 2), outputs are written atomically, an existing output is
replaced only with ``--force`` and an input never is.
"""

from __future__ import annotations

import json
from pathlib import Path

# Methods whose per-configuration residuals `--data` recomputes (`residuals_from_data`).
RECOMPUTABLE = ("position", "pose", "plane-known", "plane-unknown", "point")


def add_report_command(subparsers) -> None:
    """Register ``jaxcal report REPORT.json [--data DATA.csv] --out REPORT.html [--force]``."""
    p = subparsers.add_parser(
        "report", help="self-contained HTML page of a calibration report or a study summary"
    )
    p.add_argument("report", help="REPORT.json of 'calibrate --report', or DIR/summary.json")
    p.add_argument("--data", help="the calibration's data file (for residuals; see --help)")
    p.add_argument("--out", required=True, help="HTML page to write")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.set_defaults(run=cmd_report)


def write_calibration_html(report: dict, path, command: str | None) -> None:
    """The calibration page of ``report`` written (atomically) to ``path``; for
    ``calibrate --html``, whose outputs were checked with the others beforehand."""
    from ._files import write_text_atomic
    from ._html import calibration_page

    write_text_atomic(path, calibration_page(report, command=command))


def _report_file(doc: dict, key: str, report_path: Path) -> Path:
    """A file the report names (``robot``, ``calibrated_robot``): as written, else beside the
    report."""
    name = doc.get(key)
    if not isinstance(name, str) or not name:
        raise ValueError(
            f"{report_path}: report key '{key}' names no file, so --data cannot recompute the "
            "residuals; write the report again with 'jaxcal calibrate ... --report'"
        )
    for candidate in (Path(name), report_path.parent / name):
        if candidate.is_file():
            return candidate
    raise ValueError(
        f"{report_path}: the {key.replace('_', ' ')} file {name} (report key '{key}') is not "
        "found as written nor beside the report; run 'jaxcal report' where 'jaxcal calibrate' "
        "ran"
    )


def residuals_from_data(doc: dict, data_path: Path, report_path: Path) -> dict:
    """Per configuration, the residual size before (the nominal robot) and after (the
    calibrated one) on ``data_path``, as `CalibrationResult.configuration_residuals` writes
    them: for a report that has none. Planes: the report's (known, or identified: the
    calibrated robot is scored against the planes it identified, the nominal one against the
    plane fitted to its own terminal points); points: fitted to each robot's points."""
    from ._data import load_data
    from ._methods import Context, get_method
    from ._planes import Plane
    from ._robot_io import load_robot
    from ._validate import validate

    method = doc.get("method")
    if method not in RECOMPUTABLE:
        raise ValueError(
            f"{report_path}: --data recomputes residuals for methods {', '.join(RECOMPUTABLE)}, "
            f"not {method!r}; drop --data"
        )
    if not data_path.is_file():
        raise ValueError(f"{data_path}: data file not found; check the path")
    nominal = load_robot(_report_file(doc, "robot", report_path))
    calibrated = load_robot(_report_file(doc, "calibrated_robot", report_path))
    data = load_data(data_path, nominal, method)
    planes = {}
    for entry in doc.get("planes") or []:
        try:
            planes[int(entry["id"])] = Plane(tuple(entry["normal"]), float(entry["offset"]))
        except (KeyError, TypeError, ValueError):
            raise ValueError(
                f"{report_path}: report key 'planes' holds an entry without id, normal and "
                "offset; write the report again with 'jaxcal calibrate ... --report'"
            ) from None
    spec = get_method(method)
    if spec.kind == "plane":
        known = {p: planes[p] for p in planes} if method == "plane-known" else {}
        before = spec.build_term(nominal, data, Context(planes=known))
        after = get_method("plane-known").build_term(calibrated, data, Context(planes=planes))
    else:
        before = spec.build_term(nominal, data, Context())
        after = spec.build_term(calibrated, data, Context())
    sizes_before = validate(nominal, before)["sizes"]
    sizes_after = validate(calibrated, after)["sizes"]
    names = nominal.structure.tool_names
    tools = data.tools if data.tools is not None else [0] * data.n_configs
    labelled = spec.kind in ("plane", "point")
    return {
        "term": [0] * data.n_configs,
        "method": [method if spec.kind != "plane" else "plane"] * data.n_configs,
        "configuration": list(range(data.n_configs)),
        "label": [int(i) for i in data.ids] if labelled else [None] * data.n_configs,
        "tool": [names[int(t)] or None for t in tools],
        "before": sizes_before,
        "after": sizes_after,
    }


def _read_json(path: Path, what: str):
    from ._files import read_user_file

    text = read_user_file(path, what, ".json")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path}: not JSON (line {err.lineno}, column {err.colno}: {err.msg}); give a "
            f"{what} .json file"
        ) from None


def _is_study(path: Path, doc) -> bool:
    return isinstance(doc, list) or path.name == "summary.json"


def cmd_report(args) -> int:
    from ._cli_common import check_outputs
    from ._files import write_text_atomic
    from ._html import calibration_page, study_page

    path = Path(args.report)
    inputs = [args.report] + ([args.data] if args.data else [])
    study_meta = path.parent / "study.json"
    if study_meta.is_file():
        inputs.append(str(study_meta))
    check_outputs(inputs, [args.out], args.force)
    doc = _read_json(path, "report")
    if _is_study(path, doc):
        study = _read_json(study_meta, "study") if study_meta.is_file() else None
        if study is not None and not isinstance(study, dict):
            raise ValueError(f"{study_meta}: not a study.json of 'jaxcal sweep' (not an object)")
        if args.data:
            raise ValueError("--data is for a calibration report, not a study summary; drop it")
        try:
            page = study_page(doc, study)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        except (TypeError, KeyError, AttributeError, IndexError) as err:
            raise ValueError(
                f"{path}: a study summary with a malformed value ({type(err).__name__}: {err}); "
                "write it again with 'jaxcal sweep'"
            ) from None
    else:
        notes = []
        if args.data and isinstance(doc, dict) and "residuals" not in doc:
            doc = dict(doc, residuals=residuals_from_data(doc, Path(args.data), path))
            notes.append(
                f"Per-configuration residuals recomputed from {args.data} with the report's "
                "nominal and calibrated robot files (the report itself has none)."
            )
        elif args.data:
            data = Path(args.data)
            if not data.is_file():
                raise ValueError(f"{data}: data file not found; check the path")
            notes.append(f"{data}: not read (the report carries its own residuals).")
        try:
            page = calibration_page(doc, notes=notes)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        except (TypeError, KeyError, AttributeError, IndexError) as err:
            # A value of the wrong type deep in a hand-edited report: still the user's file.
            raise ValueError(
                f"{path}: a calibration report with a malformed value ({type(err).__name__}: "
                f"{err}); write it again with 'jaxcal calibrate ... --report'"
            ) from None
    write_text_atomic(args.out, page)
    print(f"wrote {args.out}")
    return 0
