"""jaxcal: geometric calibration of serial robots with a JAX autodiff engine.

Implements Khalil, Lemoine & Gautier, "Autonomous calibration of robots using planar points"
(1996): the Khalil-Kleinfinger robot model, the differentiable direct geometric model, the
observation matrix W of dY = W dX by `jax.jacfwd` of each method's residual, identifiable
(base) parameters by QR of W, and Gauss-Newton / Levenberg-Marquardt identification.

Importing jaxcal turns on JAX's float64 mode (``jax_enable_x64``): identification needs it.
Unless already set, it also turns XLA's CPU fusion emitters off and OpenBLAS to one thread
(see `_set_runtime_defaults`; both measured), before JAX starts its backend.
It also points JAX's persistent compilation cache at ``~/.cache/jaxcal/xla`` (override with
``JAXCAL_CACHE_DIR``, disable with ``JAXCAL_CACHE_DIR=off``) unless one is already set, so a
command-line run reuses the compiled kinematics of earlier runs instead of recompiling.
"""

import os as _os


def _set_runtime_defaults() -> None:
    """Defaults measured to matter on CPU (benchmarks/run.py), unless the user set them:

    * XLA's CPU fusion emitters duplicate the long elementwise chains of the DGM across
      fusions: with them off, the vmapped sweeps run ~25x faster, the plane observation
      matrix ~1.5x, and a 12-axis chain compiles in ~1 s instead of minutes.
    * One OpenBLAS thread: XLA's LAPACK calls (the solvers' QR, through SciPy's OpenBLAS)
      and NumPy use OpenBLAS, whose threads otherwise fight over the cores (measured:
      calibrate 2 s -> 40 ms on 2 cores; SciPy imported before jaxcal: the solve 2-3x
      slower). Only effective for an OpenBLAS not loaded yet, so import jaxcal before SciPy
      or set OPENBLAS_NUM_THREADS yourself.
    """
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        _os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
    _os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


_set_runtime_defaults()

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)


def _enable_compilation_cache() -> None:
    folder = _os.environ.get("JAXCAL_CACHE_DIR", _os.path.expanduser("~/.cache/jaxcal/xla"))
    if folder == "off" or _jax.config.jax_compilation_cache_dir:
        return
    try:
        _os.makedirs(folder, exist_ok=True)
    except OSError:  # a read-only home: run without the cache
        return
    _jax.config.update("jax_compilation_cache_dir", folder)
    _jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


_enable_compilation_cache()

from ._calibrate import CalibrationResult as CalibrationResult  # noqa: E402
from ._calibrate import calibrate as calibrate  # noqa: E402
from ._calibrate import plane_start_from_points as plane_start_from_points  # noqa: E402
from ._calibrate import structural_identifiability as structural_identifiability  # noqa: E402
from ._identifiability import Identifiability as Identifiability  # noqa: E402
from ._identifiability import base_values as base_values  # noqa: E402
from ._identifiability import identify_base_parameters as identify_base_parameters  # noqa: E402
from ._kinematics import dgm as dgm  # noqa: E402
from ._kinematics import link_frames as link_frames  # noqa: E402
from ._kinematics import terminal_point as terminal_point  # noqa: E402
from ._kinematics import tool_frame as tool_frame  # noqa: E402
from ._measurements import Problem as Problem  # noqa: E402
from ._measurements import Term as Term  # noqa: E402
from ._measurements import fit_plane_eq12 as fit_plane_eq12  # noqa: E402
from ._measurements import plane_from_abc as plane_from_abc  # noqa: E402
from ._measurements import plane_term as plane_term  # noqa: E402
from ._measurements import point_term as point_term  # noqa: E402
from ._measurements import pose_term as pose_term  # noqa: E402
from ._measurements import position_term as position_term  # noqa: E402
from ._measurements import term_residual as term_residual  # noqa: E402
from ._observation import observation_matrix as observation_matrix  # noqa: E402
from ._observation import residuals as residuals  # noqa: E402
from ._robot import Robot as Robot  # noqa: E402
from ._robot import RobotStructure as RobotStructure  # noqa: E402
from ._robot_io import load_robot as load_robot  # noqa: E402
from ._robot_io import robot_from_dict as robot_from_dict  # noqa: E402
from ._robot_io import robot_to_toml as robot_to_toml  # noqa: E402
from ._robot_io import save_robot as save_robot  # noqa: E402
from ._solvers import Solution as Solution  # noqa: E402
from ._solvers import SolverOptions as SolverOptions  # noqa: E402
from ._solvers import gauss_newton as gauss_newton  # noqa: E402
from ._solvers import levenberg_marquardt as levenberg_marquardt  # noqa: E402
from ._solvers import parameter_covariance as parameter_covariance  # noqa: E402

__version__ = "0.1.0"
