"""What every command of the command line shares: its one-line errors, option parsing
helpers and the rules for output files. Command modules import this, never `cli` itself (the
command line imports them)."""

from __future__ import annotations

import argparse
import json
import math
import shlex
from pathlib import Path

from ._files import json_safe, write_text_atomic

EXIT_USAGE = 2
EXIT_NOT_CONVERGED = 1


class UsageError(ValueError):
    """A mistake in the command line itself."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(
            f"{message} (see 'jaxcal {self.prog.split()[-1]} --help')"
            if " " in self.prog
            else message
        )


def floats(text: str, what: str, counts: tuple[int, ...]) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"{what} {text!r} is not a comma-separated list of numbers") from None
    if len(values) not in counts:
        expected = " or ".join(str(c) for c in counts)
        raise UsageError(f"{what} {text!r} has {len(values)} numbers; give {expected}")
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"{what} {text!r} has a non-finite number")
    return values


def check_seed(seed) -> None:
    if seed is not None and not 0 <= seed < 2**32:
        raise UsageError(f"--seed {seed} is out of range; give an integer from 0 to 2**32 - 1")


def positive(value: float, option: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{option} {value} must be a positive finite number")


def names_list(text: str | None, option: str = "--prefer"):
    """Comma-separated names (None: the option was not given); given but empty is an error."""
    if text is None:
        return None
    names = [p.strip() for p in text.split(",") if p.strip()]
    if not names:
        raise ValueError(f"{option} {text!r} names nothing; give comma-separated names")
    return names


def check_outputs(inputs: list[str], outputs: list[str | None], force: bool) -> None:
    """Never overwrite an input; replace an existing output only with --force."""
    resolved_inputs = {Path(p).resolve() for p in inputs if p}
    seen = set()
    for out in outputs:
        if not out:
            continue
        target = Path(out).resolve()
        if target in resolved_inputs:
            raise UsageError(f"{out}: is also an input file; write the output elsewhere")
        if target in seen:
            raise UsageError(f"{out}: named for two outputs; give each output its own file")
        seen.add(target)
        if target.is_dir():
            raise UsageError(f"{out}: is a directory; give a file name")
        if target.exists() and not force:
            raise UsageError(f"{out}: already exists; pass --force to replace it")
        if not target.parent.is_dir():
            raise UsageError(f"{out}: folder {target.parent} does not exist; create it first")


def write_json(path: str | Path, doc) -> None:
    write_text_atomic(path, json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")


def print_json(doc) -> None:
    print(json.dumps(json_safe(doc), indent=2, allow_nan=False))


def command_line(argv: list[str]) -> str:
    """The command as a shell would take it back: ``jaxcal`` and each argument quoted."""
    return "jaxcal " + " ".join(shlex.quote(str(a)) for a in argv)
