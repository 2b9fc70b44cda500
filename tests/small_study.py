"""The small study the sweep-machinery tests share (test_sweep.py, test_distributed.py): two
methods, one cell each, 4 trials of 30 configurations near the nominal PUMA 560."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PUMA = ROOT / "configs" / "puma560.toml"

STUDY = """
robot = "{robot}"
methods = ["plane-known", "position"]
solvers = ["lm"]
error_levels = [0.002]
noise = [[1e-5, 1e-5]]
n_configs = [30]
planes = ["0.3,0.2,-1.5"]
trials = 4
held_out = 12
chunk = {chunk}
seed = 3
strategy = "{strategy}"
"""


def study_text(robot=PUMA, chunk=2, strategy="plain") -> str:
    """The study; the plain strategy where only the sweep's machinery is under test (chunks,
    resumption, devices, processes: its trials compile in a fraction of the robust ones')."""
    return STUDY.format(robot=robot, chunk=chunk, strategy=strategy)
