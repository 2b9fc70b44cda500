"""What a calibration engineer knows before the data: free parameters, priors, plausibility.

* Free / fixed parameters (INTERFACE.md section 8): shell-style patterns over parameter names.
  ``free`` names what may move (default: every robot parameter), ``fix`` holds what it matches
  at its file value. The method's own unknowns (planes, anchor) stay free unless a ``fix``
  pattern names them, so ``--free 'theta*'`` calibrates joint offsets against unknown planes.
* A prior: per robot parameter, the standard deviation of the real robot's deviation from its
  nominal value, from classes (``length``, ``angle``, ``gain``) and per-parameter entries (the
  robot file's ``[prior]`` table, then ``--prior``). The estimate is then the maximum a
  posteriori one (`_problem.Prior` rows).
* Plausibility: an estimate that moves a parameter by more than `PRIOR_SIGMAS` of its prior
  (without a prior, by more than `PLAUSIBLE_LENGTH` m or `PLAUSIBLE_ANGLE` rad) is not a robot
  anyone built: the calibration ends ``implausible`` instead of writing it as converged.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math

import numpy as np

from ._robot import ANGLE_KINDS, GAIN_KINDS, LENGTH_KINDS, RobotStructure, parameter_kind

PRIOR_SIGMAS = 5.0
PLAUSIBLE_LENGTH = 0.05  # m
PLAUSIBLE_ANGLE = 0.1  # rad
PLAUSIBLE_GAIN = 0.1  # dimensionless (10% of the joint's scale)
PRIOR_CLASSES = ("length", "angle", "gain")


def parameter_class(name: str) -> str:
    """'length', 'angle' or 'gain' for a robot parameter name."""
    kind = parameter_kind(name)
    if kind in ANGLE_KINDS:
        return "angle"
    if kind in LENGTH_KINDS:
        return "length"
    if kind in GAIN_KINDS:
        return "gain"
    raise ValueError(f"{name!r} is not a robot parameter")


def split_patterns(text) -> list[str]:
    if text is None:
        return []
    if isinstance(text, str):
        return [p.strip() for p in text.split(",") if p.strip()]
    return [p for p in text if p]


def fixed_names(
    names: tuple[str, ...], robot_names: tuple[str, ...], free=None, fix=None
) -> tuple[str, ...]:
    """The names held at their values: robot parameters not matched by ``free`` (when
    given), and every name matched by ``fix``. Patterns that match nothing are an error (a
    typo would otherwise free or fix nothing silently)."""
    free_patterns, fix_patterns = split_patterns(free), split_patterns(fix)
    for option, text, patterns in (("--free", free, free_patterns), ("--fix", fix, fix_patterns)):
        if text is not None and not patterns:
            # An empty --free would free everything: the opposite of what was meant.
            raise ValueError(
                f"{option} {text!r} names no pattern; give comma-separated patterns (theta*,d7)"
            )
    for option, patterns, pool in (
        ("--free", free_patterns, names),
        ("--fix", fix_patterns, names),
    ):
        for pattern in patterns:
            if not any(fnmatch.fnmatchcase(n, pattern) for n in pool):
                preview = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
                raise ValueError(
                    f"{option} pattern {pattern!r} matches no parameter; parameters are {preview}"
                )
    robot = set(robot_names)
    fixed = set()
    if free_patterns:
        fixed |= {n for n in robot if not any(fnmatch.fnmatchcase(n, p) for p in free_patterns)}
    fixed |= {n for n in names if any(fnmatch.fnmatchcase(n, p) for p in fix_patterns)}
    return tuple(n for n in names if n in fixed)


@dataclasses.dataclass(frozen=True)
class PriorSpec:
    """Prior standard deviations (radians, metres): by class and by parameter name."""

    length: float | None = None
    angle: float | None = None
    gain: float | None = None
    per_parameter: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def empty(self) -> bool:
        return (
            self.length is None
            and self.angle is None
            and self.gain is None
            and not (self.per_parameter)
        )

    @classmethod
    def from_table(cls, table: dict[str, float]) -> PriorSpec:
        """From a robot file's [prior] table as `RobotInfo.prior` holds it (radians)."""
        table = dict(table or {})
        classes = {k: table.pop(k) for k in PRIOR_CLASSES if k in table}
        return cls(per_parameter=table, **classes)

    @classmethod
    def parse(cls, text: str) -> PriorSpec:
        """``length=SIGMA[,angle=SIGMA][,gain=SIGMA][,NAME=SIGMA...]`` (metres, radians)."""
        values: dict[str, float] = {}
        for item in split_patterns(text):
            if "=" not in item:
                raise ValueError(
                    f"--prior {text!r}: {item!r} is not KEY=SIGMA; give e.g. "
                    "length=0.001,angle=0.002"
                )
            key, value = (part.strip() for part in item.split("=", 1))
            try:
                sigma = float(value)
            except ValueError:
                raise ValueError(f"--prior {key}={value!r} is not a number") from None
            if not (math.isfinite(sigma) and sigma > 0):
                raise ValueError(f"--prior {key}={value}: a sigma must be positive and finite")
            if key in values:
                raise ValueError(f"--prior gives {key} twice")
            values[key] = sigma
        if not values:
            raise ValueError("--prior is empty; give e.g. length=0.001,angle=0.002")
        classes = {k: values.pop(k) for k in PRIOR_CLASSES if k in values}
        return cls(per_parameter=values, **classes)

    def merged(self, other: PriorSpec | None) -> PriorSpec:
        """This spec with ``other``'s entries taking precedence."""
        if other is None:
            return self
        return PriorSpec(
            length=other.length if other.length is not None else self.length,
            angle=other.angle if other.angle is not None else self.angle,
            gain=other.gain if other.gain is not None else self.gain,
            per_parameter={**self.per_parameter, **other.per_parameter},
        )

    def text(self) -> str:
        """The spec as ``--prior`` takes it (`parse`'s inverse, to 3 significant digits)."""
        items = [(k, getattr(self, k)) for k in PRIOR_CLASSES if getattr(self, k) is not None]
        items += list(self.per_parameter.items())
        return ",".join(f"{k}={v:.3g}" for k, v in items)

    def sigmas(self, structure: RobotStructure) -> dict[str, float]:
        """Robot parameter name -> sigma, for the parameters this spec covers."""
        names = structure.parameter_names
        unknown = [n for n in self.per_parameter if n not in names]
        if unknown:
            raise ValueError(
                f"prior names unknown parameter {unknown[0]!r}; parameters are "
                f"{', '.join(names[:12])}, ..."
            )
        out = {}
        for name in names:
            if name in self.per_parameter:
                out[name] = float(self.per_parameter[name])
                continue
            sigma = getattr(self, parameter_class(name))
            if sigma is not None:
                out[name] = float(sigma)
        return out


@dataclasses.dataclass(frozen=True)
class Plausibility:
    """Bounds on how far a calibration may move a parameter from its nominal value:
    ``sigmas`` times its prior sigma, or, without a prior, ``length`` m, ``angle`` rad,
    ``gain``. ``enabled=False`` turns the check off (studies of huge initial errors)."""

    length: float = PLAUSIBLE_LENGTH
    angle: float = PLAUSIBLE_ANGLE
    gain: float = PLAUSIBLE_GAIN
    sigmas: float = PRIOR_SIGMAS
    enabled: bool = True

    @classmethod
    def parse(cls, text: str | None) -> Plausibility:
        """``off``, or ``length=L[,angle=A][,gain=G][,sigmas=K]``."""
        if text is None:
            return cls()
        if text.strip().lower() == "off":
            return cls(enabled=False)
        values = {}
        for item in split_patterns(text):
            key, _, value = item.partition("=")
            key = key.strip()
            if key not in ("length", "angle", "gain", "sigmas") or not value:
                raise ValueError(
                    f"--plausible {text!r}: give off, or length=L,angle=A (also gain=G, sigmas=K)"
                )
            try:
                number = float(value)
            except ValueError:
                raise ValueError(f"--plausible {key}={value!r} is not a number") from None
            if not (math.isfinite(number) and number > 0):
                raise ValueError(f"--plausible {key}={value}: give a positive number")
            values[key] = number
        if not values:
            raise ValueError(
                "--plausible is empty: give off, or length=L,angle=A (also gain=G, sigmas=K)"
            )
        return cls(**values)

    def bound(self, name: str, prior_sigma: float | None) -> float:
        if prior_sigma is not None:
            return self.sigmas * prior_sigma
        return {"length": self.length, "angle": self.angle, "gain": self.gain}[
            parameter_class(name)
        ]

    def check(self, names, nominal, estimate, prior: dict[str, float]) -> list[dict]:
        """The robot parameters moved beyond their bound: name, change, bound (angles
        compared modulo whole turns)."""
        if not self.enabled:
            return []
        out = []
        for name, x0, x in zip(names, nominal, estimate, strict=True):
            change = float(x - x0)
            if parameter_class(name) == "angle":
                change = math.remainder(change, 2.0 * math.pi)
            limit = self.bound(name, prior.get(name))
            if not abs(change) <= limit:
                out.append({"name": name, "change": change, "bound": limit})
        return out

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def prior_vectors(names, prior: dict[str, float], x0) -> tuple[np.ndarray, np.ndarray, tuple]:
    """(center, 1/sigma, mask) over the unknown vector for a prior on some names."""
    center = np.asarray(x0, dtype=np.float64).copy()
    inv = np.zeros(len(names))
    mask = []
    for i, name in enumerate(names):
        if name in prior:
            inv[i] = 1.0 / prior[name]
        mask.append(name in prior)
    return center, inv, tuple(mask)
