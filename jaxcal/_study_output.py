"""What a study writes: one row per trial (trials.csv), one summary entry per cell
(summary.json) and the plots (convergence.png, accuracy_noise.png, accuracy_configs.png)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ._basin import STATUS_NAMES_ALL
from ._files import write_bytes_atomic
from ._solvers import CONVERGED
from ._study import Cell

# A trial counts as converged when the solver says so and the held-out residual RMS is below
# SUCCESS_FLOOR + SUCCESS_NOISE_FACTOR * (sensor noise + encoder noise x 1 m): the level a
# correct calibration reaches, far below any wrong local minimum.
SUCCESS_FLOOR = 1e-6
SUCCESS_NOISE_FACTOR = 10.0
# ... and when the calibrated robot has the truth's shape: its held-out terminal points match
# the truth's up to a similarity to this RMS (m). Plane data are fitted exactly by degenerate
# robots too (folded flat onto the plane, or shrunk to a point of it), which this rules out.
SHAPE_TOL = 1e-3

TRIAL_COLUMNS = (
    "cell",
    "trial",
    "method",
    "solver",
    "error_level",
    "n_configs",
    "noise",
    "joint_noise",
    "data_ok",
    "status",
    "converged",
    "iterations",
    "initial_error_median_m",
    "final_rms_m",
    "base_error_max",
    "z_rms",
    "shape_error_m",
)


def success_threshold(cell: Cell) -> float:
    return SUCCESS_FLOOR + SUCCESS_NOISE_FACTOR * (cell.noise + cell.joint_noise)


def rows_for(cell: Cell, start: int, out: dict) -> list[dict]:
    rows = []
    threshold = success_threshold(cell)
    for i in range(len(out["status"])):
        status = STATUS_NAMES_ALL[int(out["status"][i])]
        ok = bool(out["data_ok"][i])
        converged = (
            ok
            and int(out["status"][i]) == CONVERGED
            and float(out["final_rms"][i]) <= threshold
            and float(out["shape_error"][i]) <= SHAPE_TOL
        )
        rows.append(
            {
                "cell": cell.index,
                "trial": start + i,
                "method": cell.method,
                "solver": cell.solver,
                "error_level": cell.error_level,
                "n_configs": cell.n_configs,
                "noise": cell.noise,
                "joint_noise": cell.joint_noise,
                "data_ok": int(ok),
                "status": status if ok else "data_failed",
                "converged": int(converged),
                "iterations": int(out["iterations"][i]),
                "initial_error_median_m": float(out["initial_error"][i]),
                "final_rms_m": float(out["final_rms"][i]),
                "base_error_max": float(out["base_error"][i]),
                "z_rms": float(out["z_rms"][i]),
                "shape_error_m": float(out["shape_error"][i]),
            }
        )
    return rows


def csv_text(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=TRIAL_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buffer.getvalue()


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        if tuple(reader.fieldnames or ()) != TRIAL_COLUMNS:
            raise ValueError(f"{path}: not a trials file of this version; use another --out")
        rows = []
        for raw in reader:
            row = dict(raw)
            for key in ("cell", "trial", "n_configs", "data_ok", "converged", "iterations"):
                row[key] = int(row[key])
            for key in (
                "error_level",
                "noise",
                "joint_noise",
                "initial_error_median_m",
                "final_rms_m",
                "base_error_max",
                "z_rms",
                "shape_error_m",
            ):
                row[key] = float(row[key])
            rows.append(row)
    return rows


def summarise(cells: list[Cell], rows: list[dict]) -> list[dict]:
    """One summary entry per cell (the keys of the issue, plus medians and counts)."""
    out = []
    for cell in cells:
        mine = [r for r in rows if r["cell"] == cell.index]
        if not mine:
            continue
        valid = [r for r in mine if r["data_ok"]]
        good = [r for r in valid if r["converged"]]
        z = [r["z_rms"] for r in good if math.isfinite(r["z_rms"])]
        # The median over trials of each trial's RMS of (estimate - reference) / predicted std:
        # near 1 when the predicted standard deviations are honest, and unmoved by the odd
        # trial whose estimate jumped to a kinematically equivalent parameter set (another
        # turn of an angle, a sign-flipped frame) under large Gauss-Newton steps.
        std_ratio = float(np.median(z)) if z and (cell.noise > 0 or cell.joint_noise > 0) else None
        out.append(
            {
                "cell": cell.index,
                "method": cell.method,
                "solver": cell.solver,
                "error_level": cell.error_level,
                "n_configs": cell.n_configs,
                "noise": cell.noise,
                "joint_noise": cell.joint_noise,
                "trials": len(mine),
                "data_failed": len(mine) - len(valid),
                "converged_rate": len(good) / len(valid) if valid else None,
                # fits of the held-out data with another shape than the truth's (a folded
                # robot), whatever the solver said
                "degenerate": sum(
                    1
                    for r in valid
                    if r["final_rms_m"] <= success_threshold(cell)
                    and not r["shape_error_m"] <= SHAPE_TOL
                ),
                "initial_error_median_m": float(
                    np.median([r["initial_error_median_m"] for r in valid])
                )
                if valid
                else None,
                "final_rms_median_m": float(np.median([r["final_rms_m"] for r in good]))
                if good
                else None,
                "iterations_median": float(np.median([r["iterations"] for r in good]))
                if good
                else None,
                "base_error_median": float(np.median([r["base_error_max"] for r in good]))
                if good
                else None,
                "std_ratio": std_ratio,
                "success_threshold_m": success_threshold(cell),
            }
        )
    return out


def write_plots(summary: list[dict], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name):
        buffer = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buffer, format="png", dpi=100)
        plt.close(fig)
        write_bytes_atomic(out_dir / name, buffer.getvalue())

    series = {}
    for entry in summary:
        series.setdefault((entry["method"], entry["solver"]), []).append(entry)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (method, solver), entries in sorted(series.items()):
        points = sorted(
            (e["initial_error_median_m"], e["converged_rate"])
            for e in entries
            if e["initial_error_median_m"] is not None and e["converged_rate"] is not None
        )
        if points:
            x, y = zip(*points, strict=True)
            ax.semilogx(
                x,
                100 * np.array(y),
                "o-" if solver == "lm" else "s--",
                label=f"{method} / {solver}",
            )
    ax.axhline(95, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("median initial position error (m)")
    ax.set_ylabel("converged trials (%)")
    ax.set_title("convergence rate against initial error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "convergence.png")

    for axis_key, name, label in (
        ("noise", "accuracy_noise.png", "sensor / probe noise (m)"),
        ("n_configs", "accuracy_configs.png", "number of configurations"),
    ):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        plotted = False
        for (method, solver), entries in sorted(series.items()):
            points = sorted(
                (e[axis_key], e["final_rms_median_m"])
                for e in entries
                if e["final_rms_median_m"] is not None and e[axis_key] > 0
            )
            if len({p[0] for p in points}) >= 2:
                # Several error levels per abscissa: keep the smallest level's row.
                best = {}
                for xv, yv in points:
                    best.setdefault(xv, yv)
                x, y = zip(*sorted(best.items()), strict=True)
                ax.loglog(x, y, "o-", label=f"{method} / {solver}")
                plotted = True
        ax.set_xlabel(label)
        ax.set_ylabel("median held-out residual RMS (m)")
        ax.set_title(f"accuracy against {label.split(' (')[0]}")
        ax.grid(True, which="both", alpha=0.3)
        if plotted:
            ax.legend(fontsize=8)
        else:
            ax.text(
                0.5, 0.5, "this study varies no " + axis_key, ha="center", transform=ax.transAxes
            )
        save(fig, name)
