"""The performance targets (issues 5 and 16), each read from a run's rows with the NumPy
baseline measured in the same run beside it, and the lines of the README's performance table."""

from __future__ import annotations

from harness import TableLine, Target

PUMA = {"robot": "puma560"}


def _obs(method, n=100_000):
    return {"section": "observation", "method": method, "n_configs": n}


def _cal(method, n):
    return {"section": "calibrate", "method": method, "n_configs": n, "solver": "lm"}


def _np_cal(method, n):
    return ("numpy_calibrate", {"section": "calibrate", "method": method, "n_configs": n})


def _np_obs(method):
    # the NumPy W row of this method (at N = 100,000, or at the N the quick run times it)
    return ("numpy_observation_matrix", {"section": "observation", "method": method})


TARGETS = (
    Target("W, method 1 (plane-known), N=100,000: us/config", "observation_matrix",
           _obs("plane-known"), "us_per_config", 1.0, unit="us", issue="5",
           baseline=_np_obs("plane-known"), baseline_key="us_per_config"),
    Target("W, method 1, N=100,000: speedup vs NumPy FD (same run)", "observation_matrix",
           _obs("plane-known"), "speedup_vs_numpy", 20.0, better="higher", unit="x", issue="5"),
    Target("DGM jaxcal.dgm (N,4,4), N=100,000: us/config", "dgm",
           {"section": "dgm", "method": "transform", "n_configs": 100_000}, "us_per_config", 0.3,
           unit="us", issue="5", baseline=("numpy_dgm", {"section": "dgm", "n_configs": 100_000}),
           baseline_key="us_per_config"),
    Target("DGM terminal point only (info), N=100,000: us/config", "dgm",
           {"section": "dgm", "method": "terminal_point", "n_configs": 100_000}, "us_per_config",
           0.3, unit="us", issue="5"),
    Target("calibrate LM, method 2 (plane-unknown), N=1,000: seconds", "calibrate",
           _cal("plane-unknown", 1000), "seconds", 0.020, unit="s", issue="5",
           baseline=_np_cal("plane-unknown", 1000)),
    Target("calibrate LM, method 2, N=1,000: compile seconds", "calibrate",
           _cal("plane-unknown", 1000), "compile_seconds", 3.0, unit="s", issue="5"),
    Target("W for 1,000,000 configs in chunks: child peak RSS", "memory_observation_matrix",
           {"method": "plane-known", "chunk": 100_000}, "child_peak_rss_mb", 2048.0, unit="MB",
           issue="5"),
    Target("W, pose, N=100,000: us/config", "observation_matrix", _obs("pose"),
           "us_per_config", 2.0, unit="us", issue="16", baseline=_np_obs("pose"),
           baseline_key="us_per_config"),
    Target("calibrate LM, position, N=10,000: seconds", "calibrate", _cal("position", 10_000),
           "seconds", 0.150, unit="s", issue="16",
           baseline=_np_cal("position", 10_000)),
    Target("calibrate LM, pose, N=10,000: seconds", "calibrate", _cal("pose", 10_000),
           "seconds", 0.300, unit="s", issue="16",
           baseline=_np_cal("pose", 10_000)),
    Target("calibrate LM, plane-known, N=10,000: seconds", "calibrate",
           _cal("plane-known", 10_000), "seconds", 0.060, unit="s", issue="16",
           baseline=_np_cal("plane-known", 10_000)),
    Target("calibrate LM, plane-unknown, N=10,000: seconds", "calibrate",
           _cal("plane-unknown", 10_000), "seconds", 0.060, unit="s", issue="16",
           baseline=_np_cal("plane-unknown", 10_000)),
    Target("sweep, method 2, LM, 100 configs, whole trials: trials/s", "sweep",
           {"section": "sweep", "default": True}, "trials_per_second", 400.0, better="higher",
           unit="trials/s", issue="16",
           baseline=("numpy_sweep", {"section": "sweep"}), baseline_key="trials_per_second"),
    Target("jaxcal design, 40 plane touches, fresh process (compile included): seconds",
           "design_cli", {"section": "design", "status": 0}, "seconds", 20.0, unit="s",
           issue="13"),
)  # fmt: skip


def _us(row):
    return f"{row['us_per_config']:.3g} us/config"


def _ms(row):
    return f"{row['seconds'] * 1e3:.3g} ms" + (
        f" ({row['iterations']} iterations)" if row.get("iterations") else ""
    )


def _numpy_us(row, base):
    at = "" if base["n_configs"] == row["n_configs"] else f" at N = {base['n_configs']:,}"
    ratio = base["us_per_config"] / row["us_per_config"]
    return f"NumPy FD {base['us_per_config']:.3g} us{at} ({ratio:.0f}x)"


def _seconds(value):
    return f"{value * 1e3:.3g} ms" if value < 1 else f"{value:.3g} s"


def _numpy_ms(row, base):
    return f"NumPy GN {_seconds(base['seconds'])} ({base['seconds'] / row['seconds']:.0f}x)"


def _trials(row):
    return f"{row['trials_per_second']:.0f} trials/s"


def _numpy_trials(row, base):
    return f"NumPy GN {base['trials_per_second']:.0f} trials/s (solves only)"


TABLE = (
    TableLine("W, method 1 (plane-known), N = 100,000", ("observation_matrix", _obs("plane-known")),
              _us, _np_obs("plane-known"), _numpy_us, TARGETS[0].text),
    TableLine("W, pose, N = 100,000", ("observation_matrix", _obs("pose")), _us,
              _np_obs("pose"), _numpy_us, TARGETS[7].text),
    TableLine("W, position, N = 100,000", ("observation_matrix", _obs("position")), _us,
              _np_obs("position"), _numpy_us),
    TableLine("DGM, full (N,4,4), N = 100,000",
              ("dgm", {"section": "dgm", "method": "transform", "n_configs": 100_000}), _us,
              ("numpy_dgm", {"section": "dgm", "n_configs": 100_000}),
              lambda r, b: f"NumPy {b['us_per_config']:.3g} us "
              f"({b['seconds'] / r['seconds']:.1f}x)",
              TARGETS[2].text),
    TableLine("terminal point only, N = 100,000",
              ("dgm", {"section": "dgm", "method": "terminal_point", "n_configs": 100_000}), _us),
    TableLine("calibrate, LM, method 2, N = 1,000", ("calibrate", _cal("plane-unknown", 1000)),
              _ms, _np_cal("plane-unknown", 1000),
              _numpy_ms, TARGETS[4].text),
    TableLine("compile of that calibrate", ("calibrate", _cal("plane-unknown", 1000)),
              lambda r: f"{r['compile_seconds']:.2g} s", target=TARGETS[5].text),
    TableLine("calibrate, LM, position, N = 10,000", ("calibrate", _cal("position", 10_000)),
              _ms, _np_cal("position", 10_000), _numpy_ms,
              TARGETS[8].text),
    TableLine("calibrate, LM, pose, N = 10,000", ("calibrate", _cal("pose", 10_000)), _ms,
              _np_cal("pose", 10_000), _numpy_ms,
              TARGETS[9].text),
    TableLine("calibrate, LM, plane-known, N = 10,000", ("calibrate", _cal("plane-known", 10_000)),
              _ms, _np_cal("plane-known", 10_000),
              _numpy_ms, TARGETS[10].text),
    TableLine("calibrate, LM, plane-unknown, N = 10,000",
              ("calibrate", _cal("plane-unknown", 10_000)), _ms,
              _np_cal("plane-unknown", 10_000), _numpy_ms,
              TARGETS[11].text),
    TableLine("sweep, method 2, LM, 100 configs, whole trials",
              ("sweep", {"section": "sweep", "default": True}), _trials,
              ("numpy_sweep", {"section": "sweep"}), _numpy_trials, TARGETS[12].text),
    TableLine("W for 1,000,000 configurations, chunks of 1e5",
              ("memory_observation_matrix", {"method": "plane-known", "chunk": 100_000}),
              lambda r: f"{r['child_peak_rss_mb']:.0f} MB peak", target=TARGETS[6].text),
    TableLine("IRB 120-like, 3 point tools, base xyz/rpy, prior, N = 1,000",
              ("calibrate", {"robot": "irb120_like", "n_configs": 1000,
                             "detail": "lm, 3 point tools, prior"}),
              lambda r: f"{r['seconds'] * 1e3:.3g} ms (compile {r['compile_seconds']:.2g} s)"),
    TableLine("the same without a prior",
              ("calibrate", {"robot": "irb120_like", "n_configs": 1000,
                             "detail": "lm, 3 point tools, no prior"}),
              lambda r: f"{r['seconds'] * 1e3:.3g} ms (compile {r['compile_seconds']:.2g} s)"),
    TableLine("Panda, measured (MUKCa), point + 50 mm distance + prior, front.csv",
              ("calibrate", {"robot": "panda_mukca", "detail": "measured, distance, prior"}),
              lambda r: f"{r['seconds'] * 1e3:.3g} ms (compile {r['compile_seconds']:.2g} s; "
              f"held out {r['held_out_mean_m'] * 1e3:.2f} mm)"),
    TableLine("design, 40 plane touches (library, first call / warm)",
              ("design", {"method": "plane-known"}),
              lambda r: f"{r['compile_included_seconds']:.3g} s / {r['seconds']:.3g} s"),
    TableLine("design, 40 configurations, position (first call / warm)",
              ("design", {"method": "position"}),
              lambda r: f"{r['compile_included_seconds']:.3g} s / {r['seconds']:.3g} s"),
    TableLine("jaxcal design, 40 plane touches, fresh process", ("design_cli", {}),
              lambda r: f"{r['seconds']:.3g} s", target=TARGETS[13].text),
    TableLine("study over 2 processes x 1 core (jax.distributed)",
              ("distributed", {"detail": "2 processes x 1 core"}), _trials,
              ("distributed", {"detail": "1 process x 2 cores"}),
              lambda r, b: f"1 process x 2 cores {b['trials_per_second']:.0f} trials/s"),
    TableLine("calibrate, LM, position, N = 1,000 (peer's data)",
              ("calibrate", {"section": "peers", "n_configs": 1000}), _ms,
              ("peer_calibrate", {"n_configs": 1000, "peer_method": "lm"}),
              lambda r, b: f"pybotics (scipy lm) {b['seconds']:.2g} s "
              f"({b['seconds'] / r['seconds']:.0f}x)"),
)  # fmt: skip
