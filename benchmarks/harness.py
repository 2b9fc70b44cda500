"""The benchmark harness: timing, rows, the environment row, JSON, target verdicts, the gate
against a committed baseline and the README's performance table.

A `Harness` holds the rows of one run; every section receives it (no module state). A row is a
dict with ``name, robot, method, n_configs, seconds, us_per_config, compile_seconds,
peak_rss_mb`` (None where not applicable) plus extras (``detail``, ``section``, ``repeats``,
``speedup_vs_numpy``, ``solver``, ``trials_per_second``, ...).

Timing rules: ``seconds`` is the median over repeats after a warm-up call, with
`jax.block_until_ready` on every JAX output; ``compile_seconds`` is the first call minus that
median (tracing and XLA compilation). NumPy calls are not warmed up (nothing to compile) and are
repeated fewer times when slow.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
ROW_PREFIX = "ROW "  # a child process prints each of its rows as ROW {json}

HEADER = (
    f"{'name':<26} {'robot':<10} {'method':<14} {'detail':<24} {'N':>8} {'seconds':>10} "
    f"{'us/config':>10} {'compile s':>9} {'vs numpy':>9} {'RSS MB':>7}  notes"
)


def peak_rss_mb() -> float:
    """Peak resident set of this process, MB: VmHWM (Linux), else ru_maxrss.

    VmHWM belongs to the current address space; ru_maxrss of a child started by fork + exec
    also counts the parent's resident set at the fork, so it would overstate a child's peak."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def block(value):
    import jax

    return jax.block_until_ready(value)


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "?"


def git_state() -> str:
    """The measured jaxcal: commit, and "+dirty" when the working tree has changes."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty=+dirty"],
            capture_output=True, text=True, cwd=ROOT, timeout=10,
        )  # fmt: skip
        return out.stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _fmt(value, spec):
    return format(value, spec) if isinstance(value, int | float) and value is not None else "-"


class Harness:
    """The rows of one run, the current section, and the timing helpers.

    ``budget``: seconds of repeats per measurement at most (at least one repeat is taken);
    ``echo_rows``: print each row as a ROW json line too (a child process's output)."""

    def __init__(self, quick: bool = False, budget: float = 3.0, echo_rows: bool = False):
        self.quick = quick
        self.budget = budget
        self.echo_rows = echo_rows
        self.rows: list[dict] = []
        self.section_key = ""
        self.started = time.perf_counter()

    # ------------------------------------------------------------------------- timing

    def measure(
        self, fn, warmup=True, min_repeats=5, min_seconds=0.3, max_repeats=200, budget=None
    ):
        """(first-call seconds or None, median seconds, repeats).

        Repeats at least ``min_repeats`` times and for at least ``min_seconds``; ``budget`` (s)
        caps the repeats of slow calls (at least one repeat is always taken)."""
        budget = self.budget if budget is None else budget
        first = None
        if warmup:
            t0 = time.perf_counter()
            block(fn())
            first = time.perf_counter() - t0
        times = []
        begin = time.perf_counter()
        while True:
            t0 = time.perf_counter()
            block(fn())
            times.append(time.perf_counter() - t0)
            spent = time.perf_counter() - begin
            if len(times) >= max_repeats:
                break
            if len(times) >= min_repeats and spent >= min_seconds:
                break
            if spent + times[-1] > budget and spent >= min_seconds:
                break
        return first, float(np.median(times)), len(times)

    def measure_numpy(self, fn, budget=None):
        """NumPy calls (nothing to compile, so no warm-up): up to 5 repeats within ``budget``
        (default: the harness's, a third of it in a quick run)."""
        if budget is None and self.quick:
            budget = self.budget / 3
        _, median, n = self.measure(fn, warmup=False, min_repeats=5, min_seconds=0.2, budget=budget)
        return median, n

    # ------------------------------------------------------------------------- rows

    def section(self, title: str, key: str) -> None:
        self.section_key = key
        print(f"\n== {title}  (t = {time.perf_counter() - self.started:.0f} s)", flush=True)

    def add(self, name, robot, method, n, seconds, compile_seconds=None, detail="", notes="",
            **extra) -> dict:  # fmt: skip
        us = seconds / n * 1e6 if (seconds is not None and n) else None
        row = dict(
            name=name,
            robot=robot,
            method=method,
            n_configs=n,
            seconds=seconds,
            us_per_config=us,
            compile_seconds=None if compile_seconds is None else max(compile_seconds, 0.0),
            peak_rss_mb=round(peak_rss_mb(), 1),
            detail=detail,
            section=self.section_key,
            **extra,
        )
        if notes:
            row["notes"] = notes
        self.rows.append(row)
        if self.echo_rows:
            print(ROW_PREFIX + json.dumps(row, default=json_default), flush=True)
        self.print_row(row)
        return row

    def adopt(self, row: dict) -> None:
        """A row measured elsewhere (a child process), kept as it is."""
        self.rows.append(row)
        self.print_row(row)

    @staticmethod
    def print_row(row: dict) -> None:
        speed = row.get("speedup_vs_numpy")
        n = row.get("n_configs")
        print(
            f"{row['name']:<26} {row.get('robot') or '-':<10} {row.get('method') or '-':<14} "
            f"{row.get('detail') or '':<24} {_fmt(n, '>8d')} {_fmt(row.get('seconds'), '>10.4g')} "
            f"{_fmt(row.get('us_per_config'), '>10.4g')} "
            f"{_fmt(row.get('compile_seconds'), '>9.3g')}"
            f" {(_fmt(speed, '>8.3g') + 'x') if speed else '        -'} "
            f"{row.get('peak_rss_mb') or 0:>7.0f}  {row.get('notes', '')}",
            flush=True,
        )

    def find(self, name, **keys) -> dict | None:
        for row in reversed(self.rows):
            if row["name"] == name and all(row.get(k) == v for k, v in keys.items()):
                return row
        return None

    def write_json(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.rows, indent=1, default=json_default) + "\n")


def environment_row(quick: bool, tuned: bool) -> dict:
    import jax

    import jaxcal

    return dict(
        name="environment", robot=None, method=None, n_configs=None, seconds=None,
        us_per_config=None, compile_seconds=None, peak_rss_mb=round(peak_rss_mb(), 1),
        detail=("quick" if quick else "full") + (" tuned" if tuned else ""),
        jax=jax.__version__, numpy=np.__version__, jaxcal=jaxcal.__version__,
        python=platform.python_version(), machine=platform.processor() or platform.machine(),
        cpu_count=os.cpu_count(), backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()], x64=bool(jax.config.jax_enable_x64),
        compilation_cache=jax.config.jax_compilation_cache_dir,
        xla_flags=os.environ.get("XLA_FLAGS"),
        openblas_num_threads=os.environ.get("OPENBLAS_NUM_THREADS"),
        load_average_start=load_average(), git=git_state(),
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
    )  # fmt: skip


# ----------------------------------------------------------------------------- targets


@dataclasses.dataclass(frozen=True)
class Target:
    """One performance target: the row it reads (``name`` and ``keys`` to match), the value
    (``key``), the limit, which side is better, and the baseline row shown beside it (a
    NumPy row measured in the same run, found the same way; its ``baseline_key`` value)."""

    text: str
    name: str
    keys: dict
    key: str
    limit: float
    better: str = "lower"
    unit: str = ""
    baseline: tuple[str, dict] | None = None
    baseline_key: str = "seconds"
    issue: str = ""

    def evaluate(self, harness: Harness) -> dict:
        row = harness.find(self.name, **self.keys)
        value = None if row is None else row.get(self.key)
        if value is None:
            verdict = "n/a"
        elif self.better == "lower":
            verdict = "PASS" if value <= self.limit else "MISS"
        else:
            verdict = "PASS" if value >= self.limit else "MISS"
        off = None
        if value is not None and value > 0:
            off = value / self.limit if self.better == "lower" else self.limit / value
        base = harness.find(self.baseline[0], **self.baseline[1]) if self.baseline else None
        base_value = None if base is None else base.get(self.baseline_key)
        return dict(
            name="target", robot=row and row.get("robot"), method=row and row.get("method"),
            n_configs=row and row.get("n_configs"), seconds=row and row.get("seconds"),
            us_per_config=row and row.get("us_per_config"),
            compile_seconds=row and row.get("compile_seconds"),
            peak_rss_mb=round(peak_rss_mb(), 1), detail=self.text, target=self.text,
            measured=value, limit=self.limit, unit=self.unit, better=self.better,
            verdict=verdict, off_by=off, issue=self.issue, section="targets",
            baseline_name=self.baseline[0] if self.baseline else None,
            baseline_value=base_value, baseline_n_configs=base and base.get("n_configs"),
        )  # fmt: skip


def print_verdict(entry: dict) -> None:
    value, unit = entry["measured"], entry["unit"]
    shown = "-" if value is None else f"{value:.4g} {unit}"
    factor = "" if entry["verdict"] != "MISS" else f"  ({entry['off_by']:.3g}x off)"
    beside = ""
    if entry.get("baseline_value") is not None:
        n = entry.get("baseline_n_configs")
        at = f" at N={n:,}" if n else ""
        beside = f"  [NumPy {entry['baseline_value']:.4g} {unit}{at}]"
    print(
        f"  {entry['verdict']:<5} {entry['target']:<60} measured {shown:<15} limit "
        f"{entry['limit']:g} {unit}{factor}{beside}",
        flush=True,
    )


# ----------------------------------------------------------------------------- gate

GATE_KEYS = ("name", "robot", "method", "n_configs", "solver", "detail")


def gate_key(row: dict) -> tuple:
    return tuple(row.get(k) for k in GATE_KEYS)


def gate(rows: list[dict], baseline: list[dict], tolerance: float, print_fn=print) -> list[dict]:
    """Compare each timed row with the baseline row of the same (name, robot, method,
    n_configs, solver, detail); returns the rows slower than ``tolerance`` x baseline.
    Prints one line per comparison (and the rows that have no counterpart)."""
    timed = {
        gate_key(r): r
        for r in baseline
        if r.get("name") not in ("environment", "target") and r.get("seconds")
    }
    failures = []
    print_fn(f"{'':<6} {'name':<26} {'method':<14} {'detail':<26} {'N':>8} {'baseline s':>11} "
             f"{'this run s':>11} {'ratio':>7}")  # fmt: skip
    for row in rows:
        if row.get("name") in ("environment", "target") or not row.get("seconds"):
            continue
        base = timed.get(gate_key(row))
        label = (
            f"{row['name']:<26} {row.get('method') or '-':<14} {str(row.get('detail'))[:26]:<26} "
            f"{_fmt(row.get('n_configs'), '>8d')}"
        )
        if base is None:
            print_fn(f"{'new':<6} {label} {'-':>11} {row['seconds']:>11.4g}")
            continue
        ratio = row["seconds"] / base["seconds"]
        verdict = "SLOW" if ratio > tolerance else "ok"
        print_fn(
            f"{verdict:<6} {label} {base['seconds']:>11.4g} {row['seconds']:>11.4g} {ratio:>7.2f}"
        )
        if ratio > tolerance:
            failures.append(dict(row=row, baseline=base, ratio=ratio))
    return failures


# ----------------------------------------------------------------------------- README table

TABLE_BEGIN = "<!-- perf-table:begin -->"
TABLE_END = "<!-- perf-table:end -->"


@dataclasses.dataclass(frozen=True)
class TableLine:
    """One line of the README's performance table: a label, how to show this run's row, the
    NumPy (or peer) row beside it, and the target it belongs to (matched by text)."""

    label: str
    row: tuple[str, dict]
    show: Callable[[dict], str]
    baseline: tuple[str, dict] | None = None
    show_baseline: Callable[[dict, dict], str] | None = None
    target: str | None = None


def markdown_table(rows: list[dict], lines: list[TableLine], env: dict) -> str:
    """The performance table as Markdown, from a run's rows; a line whose row the run does
    not have is left out."""
    by_text = {r["target"]: r for r in rows if r.get("name") == "target"}

    def find(name, keys):
        for row in reversed(rows):
            if row.get("name") == name and all(row.get(k) == v for k, v in keys.items()):
                return row
        return None

    out = [
        "| measurement | jaxcal | baseline, same run | target |",
        "| --- | --- | --- | --- |",
    ]
    for line in lines:
        row = find(*line.row)
        if row is None or row.get("seconds") is None:
            continue
        base = find(*line.baseline) if line.baseline else None
        beside = line.show_baseline(row, base) if (base and line.show_baseline) else ""
        target = ""
        if line.target and line.target in by_text:
            t = by_text[line.target]
            sign = "<=" if t["better"] == "lower" else ">="
            target = f"{sign} {t['limit']:g} {t['unit']}: {t['verdict']}"
        out.append(f"| {line.label} | {line.show(row)} | {beside} | {target} |")
    detail = env.get("detail", "")
    out.append("")
    out.append(
        f"Generated by `benchmarks/run.py --markdown` ({detail} run, git {env.get('git')}, "
        f"{env.get('date')}, {env.get('total_seconds', 0):.0f} s; jax {env.get('jax')}, "
        f"{env.get('cpu_count')} CPUs, load average {env.get('load_average_start')} at the "
        "start). Medians after warm-up; the machine is shared, so compare ratios within a run."
    )
    return "\n".join(out) + "\n"


def replace_between_markers(text: str, table: str) -> str:
    """``text`` with the part between the perf-table markers replaced by ``table``."""
    begin, end = text.find(TABLE_BEGIN), text.find(TABLE_END)
    if begin < 0 or end < begin:
        raise ValueError(
            f"README has no {TABLE_BEGIN} ... {TABLE_END} markers; add them around the table"
        )
    return text[: begin + len(TABLE_BEGIN)] + "\n" + table + text[end:]


def write_json_rows(path: Path, rows) -> Path:
    """A standalone benchmark's rows as JSON at ``path`` (its folder made), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(rows, indent=1, default=json_default) + "\n")
    return path


def write_atomic(path: Path, text: str) -> None:
    """Write via a temporary file in the same folder and rename it into place."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
