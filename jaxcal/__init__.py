"""jaxcal: geometric calibration of serial robots with a JAX autodiff engine.

Implements Khalil, Lemoine & Gautier, "Autonomous calibration of robots using planar points"
(1996): the Khalil-Kleinfinger robot model, the differentiable direct geometric model, the
observation matrix W of dY = W dX by `jax.jacfwd` of each method's residual, identifiable
(base) parameters by QR of W, and Gauss-Newton / Levenberg-Marquardt identification.

Importing jaxcal changes nothing in your process. Identification needs float64: call
`jaxcal.configure_runtime()` first (float64, the XLA CPU flags and BLAS threads measured to
matter, and JAX's persistent compilation cache), or at least
``jax.config.update("jax_enable_x64", True)``; loading a robot and the entry points that
identify parameters say so when float64 is off.
"""

from ._bundled import bundled_robot_path as bundled_robot_path
from ._calibrate import CalibrationResult as CalibrationResult
from ._calibrate import calibrate as calibrate
from ._calibrate import plane_start_from_points as plane_start_from_points
from ._calibrate import structural_identifiability as structural_identifiability
from ._data import Dataset as Dataset
from ._data import load_data as load_data
from ._data import save_data as save_data
from ._design import Design as Design
from ._design import criterion_loss as criterion_loss
from ._design import criterion_value as criterion_value
from ._design import design as design
from ._design import design_criterion as design_criterion
from ._design import design_loss as design_loss
from ._design import parameter_scale as parameter_scale
from ._design import scaled_observation_matrix as scaled_observation_matrix
from ._design import with_joints as with_joints
from ._identifiability import Identifiability as Identifiability
from ._identifiability import base_values as base_values
from ._identifiability import identify_base_parameters as identify_base_parameters
from ._kinematics import dgm as dgm
from ._kinematics import link_frames as link_frames
from ._kinematics import terminal_point as terminal_point
from ._kinematics import tool_frame as tool_frame
from ._measurements import Term as Term
from ._measurements import distance_term as distance_term
from ._measurements import plane_term as plane_term
from ._measurements import point_term as point_term
from ._measurements import pose_term as pose_term
from ._measurements import position_term as position_term
from ._measurements import term_residual as term_residual
from ._methods import METHODS as METHODS
from ._methods import Context as Context
from ._methods import Method as Method
from ._methods import get_method as get_method
from ._observation import observation_matrix as observation_matrix
from ._observation import residuals as residuals
from ._planes import Plane as Plane
from ._planes import fit_plane_eq12 as fit_plane_eq12
from ._planes import parse_planes as parse_planes
from ._priors import Plausibility as Plausibility
from ._priors import PriorSpec as PriorSpec
from ._problem import BaseProblem as BaseProblem
from ._problem import Prior as Prior
from ._problem import Problem as Problem
from ._problem import solve_base as solve_base
from ._robot import Robot as Robot
from ._robot import RobotInfo as RobotInfo
from ._robot import RobotStructure as RobotStructure
from ._robot import ToolSpec as ToolSpec
from ._robot_io import load_robot as load_robot
from ._robot_io import robot_from_dict as robot_from_dict
from ._robot_io import robot_to_toml as robot_to_toml
from ._robot_io import save_robot as save_robot
from ._runtime import configure_runtime as configure_runtime
from ._simulate import ErrorScale as ErrorScale
from ._simulate import Noise as Noise
from ._simulate import patch_touches as patch_touches
from ._simulate import perturb as perturb
from ._simulate import simulate_data as simulate_data
from ._solvers import Solution as Solution
from ._solvers import SolverOptions as SolverOptions
from ._solvers import gauss_newton as gauss_newton
from ._solvers import levenberg_marquardt as levenberg_marquardt
from ._solvers import parameter_covariance as parameter_covariance
from ._study import Study as Study
from ._study import load_study as load_study
from ._sweep import TrialRunner as TrialRunner
from ._sweep import run_study as run_study
from ._validate import split_holdout as split_holdout
from ._validate import validate as validate


def plane_from_abc(a: float, b: float, c: float):
    """Unit normal and offset (n . x = d) of the paper's plane a x + b y + c z + 1 = 0 (eq. 6);
    `Plane.from_abc` gives the plane itself."""
    return Plane.from_abc(a, b, c).as_pair()


__version__ = "0.1.0"
