"""`jaxcal report` and `calibrate --html` (INTERFACE.md section 13): the command-line side of
`jaxcal._html`, kept out of `cli.py` so the pages can grow without touching the core commands.

Same rules as the rest of the CLI: a user mistake raises ValueError (one line
``jaxcal: error: ...``, exit status 2), outputs are written atomically, an existing output is
replaced only with ``--force`` and an input never is.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

NO_RESIDUALS_NOTE = (
    "per-configuration residuals need a report written by 'jaxcal calibrate' of this version "
    "(report key 'residuals'); this report has none, and recomputing them from --data is not "
    "implemented yet"
)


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
        if args.data:
            data = Path(args.data)
            if not data.is_file():
                raise ValueError(f"{data}: data file not found; check the path")
            if isinstance(doc, dict) and "residuals" not in doc:
                notes.append(f"{data}: {NO_RESIDUALS_NOTE}.")
                print(f"jaxcal: note: {data}: {NO_RESIDUALS_NOTE}", file=sys.stderr)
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
