"""Identifiable (base) parameters from the rank structure of W, eq. (5) and reference [15].

Given W computed at random configurations, the columns are taken in preference order (the
contract's parameter order unless the user gives another) and a column is kept when it is not
in the span of the columns kept before it: exactly the pivot-free QR decomposition of [15], done
as Gram-Schmidt with re-orthogonalisation so that the span tested is the span of the *kept*
columns only.

Tolerances (stated and reported):
* A column whose norm is at most ``null_tol`` times the largest column norm has no effect on
  the measurements at all; it is reported as such and not rescaled (scaling would blow rounding
  noise up to a unit vector).
* Every other column is scaled to unit norm, so the residual norm of a column after projection
  on the kept span is the sine of its angle to that span. It is dependent when that sine is at
  most ``rank_tol`` (default 1e-8): structural dependencies leave ~1e-15, while independent
  columns at random configurations stay far above 1e-6. The smallest kept and largest dropped
  sines are reported so the margin is visible.
"""

from __future__ import annotations

import dataclasses

import numpy as np

DEFAULT_RANK_TOL = 1e-8
DEFAULT_NULL_TOL = 1e-10
# Regrouping coefficients below this (on scaled columns) are rounding noise.
COEFFICIENT_TOL = 1e-8


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """The outcome of the rank analysis.

    Attributes:
        parameters: all names, in the contract's order.
        identifiable: kept (base) parameters, in the contract's order.
        non_identifiable: dropped parameters, in the contract's order.
        no_effect: the dropped parameters whose column is identically zero.
        rank: number of identifiable parameters.
        regrouping: kept name -> {dropped name: coefficient}: a change of a dropped parameter
            acts on the measurements as coefficient x that change of the kept one, so with the
            dropped parameters held at nominal, the identified value of a kept parameter is its
            own value plus the sum of coefficient x (dropped value - its nominal) (eq. 5).
        condition_number: of the kept columns, scaled to unit norm.
        sines: per parameter, the sine of its column's angle to the span of the kept columns
            before it in preference order (0 for no-effect columns).
        rank_tol, null_tol: the tolerances used.
        order: the preference order used.
        fixed: the parameters held at their values by the user (``--fix``, or not named by
            ``--free``): not candidates, neither identifiable nor counted as non-identifiable.
    """

    parameters: tuple[str, ...]
    identifiable: tuple[str, ...]
    non_identifiable: tuple[str, ...]
    no_effect: tuple[str, ...]
    rank: int
    regrouping: dict[str, dict[str, float]]
    condition_number: float
    sines: dict[str, float]
    rank_tol: float
    null_tol: float
    order: tuple[str, ...]
    fixed: tuple[str, ...] = ()

    @property
    def kept_mask(self) -> np.ndarray:
        kept = set(self.identifiable)
        return np.array([name in kept for name in self.parameters])

    @property
    def margin(self) -> tuple[float, float]:
        """(smallest sine among kept columns, largest sine among dropped ones)."""
        kept = [self.sines[n] for n in self.identifiable]
        dropped = [
            self.sines[n]
            for n in self.non_identifiable
            if n not in self.no_effect and n in self.sines
        ]
        return (min(kept) if kept else float("nan"), max(dropped) if dropped else 0.0)

    def to_json(self, method: str | None = None) -> dict:
        smallest_kept, largest_dropped = self.margin
        doc = {
            "method": method,
            "parameters": list(self.parameters),
            "identifiable": list(self.identifiable),
            "non_identifiable": list(self.non_identifiable),
            "no_effect": list(self.no_effect),
            "rank": self.rank,
            "regrouping": self.regrouping,
            "condition_number": self.condition_number,
            "rank_tolerance": self.rank_tol,
            "null_tolerance": self.null_tol,
            "smallest_kept_sine": smallest_kept,
            "largest_dropped_sine": largest_dropped,
            "preference_order": list(self.order),
            "fixed": list(self.fixed),
        }
        return doc


def preference_order(names: tuple[str, ...], prefer: list[str] | tuple[str, ...] | None):
    """The names a user prefers first (in their order), then the rest in contract order."""
    if not prefer:
        return tuple(names)
    unknown = [p for p in prefer if p not in names]
    if unknown:
        raise ValueError(
            f"--prefer names unknown parameter {unknown[0]!r}; parameters are {', '.join(names)}"
        )
    if len(set(prefer)) != len(prefer):
        raise ValueError("--prefer lists a parameter twice; name each once")
    rest = [n for n in names if n not in prefer]
    return tuple(prefer) + tuple(rest)


def identify_base_parameters(
    observation_matrix,
    names: tuple[str, ...],
    prefer=None,
    rank_tol: float = DEFAULT_RANK_TOL,
    null_tol: float = DEFAULT_NULL_TOL,
    fixed=(),
) -> Identifiability:
    """Rank analysis of an observation matrix W (rows: measurements, columns: ``names``).

    ``fixed``: names held at their values (not candidates): their columns are left out, so
    the identifiable set is chosen among the others (INTERFACE.md section 8, ``--fix``).
    """
    w = np.asarray(observation_matrix, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ValueError(f"observation matrix has shape {w.shape}; expected (m, {len(names)})")
    fixed_set = set(fixed)
    unknown_fixed = fixed_set - set(names)
    if unknown_fixed:
        raise ValueError(f"fixed names {sorted(unknown_fixed)} are not parameters")
    all_names = tuple(names)
    if fixed_set:
        columns = [i for i, n in enumerate(all_names) if n not in fixed_set]
        inner = identify_base_parameters(
            w[:, columns],
            tuple(all_names[i] for i in columns),
            prefer=[p for p in (prefer or []) if p not in fixed_set] or None,
            rank_tol=rank_tol,
            null_tol=null_tol,
        )
        return dataclasses.replace(
            inner,
            parameters=all_names,
            order=tuple(n for n in preference_order(all_names, prefer) if n not in fixed_set),
            fixed=tuple(n for n in all_names if n in fixed_set),
        )
    if not np.all(np.isfinite(w)):
        raise ValueError("observation matrix has NaN or inf entries; check the robot and data")
    order = preference_order(tuple(names), prefer)
    position = {n: i for i, n in enumerate(names)}
    # Divide by the largest entry first: column norms of a W near the float range's ends
    # would overflow or underflow, and every decision below is scale-free.
    biggest_entry = float(np.max(np.abs(w))) if w.size else 0.0
    if biggest_entry > 0:
        w = w / biggest_entry
    norms = np.linalg.norm(w, axis=0)
    biggest = norms.max() if norms.size else 0.0
    null = norms <= null_tol * max(biggest, 1e-300)

    basis: list[np.ndarray] = []
    kept_set, sines = set(), {}
    for name in order:
        col = position[name]
        if null[col]:
            sines[name] = 0.0
            continue
        v = w[:, col] / norms[col]
        for _ in range(2):  # twice is enough (Kahan-Parlett re-orthogonalisation)
            for q in basis:
                v = v - (q @ v) * q
        sine = float(np.linalg.norm(v))
        sines[name] = sine
        if sine > rank_tol:
            basis.append(v / sine)
            kept_set.add(name)

    identifiable = tuple(n for n in names if n in kept_set)
    non_identifiable = tuple(n for n in names if n not in kept_set)
    no_effect = tuple(n for n in names if null[position[n]])

    kept_idx = [position[n] for n in identifiable]
    scaled_kept = w[:, kept_idx] / norms[kept_idx]
    if kept_idx:
        singular = np.linalg.svd(scaled_kept, compute_uv=False)
        condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else float("inf")
    else:
        condition = float("nan")

    regrouping: dict[str, dict[str, float]] = {n: {} for n in identifiable}
    dependent = [n for n in non_identifiable if not null[position[n]]]
    if dependent and kept_idx:
        dep_idx = [position[n] for n in dependent]
        scaled_dep = w[:, dep_idx] / norms[dep_idx]
        coeffs_scaled, *_ = np.linalg.lstsq(scaled_kept, scaled_dep, rcond=None)
        # Back to physical units: W_d = W_b beta  with  beta = diag(1/|W_b|) beta_s diag(|W_d|).
        coeffs = coeffs_scaled * norms[dep_idx][None, :] / norms[kept_idx][:, None]
        for i, kept_name in enumerate(identifiable):
            for k, dropped_name in enumerate(dependent):
                if abs(coeffs_scaled[i, k]) > COEFFICIENT_TOL:
                    regrouping[kept_name][dropped_name] = float(coeffs[i, k])
    return Identifiability(
        parameters=tuple(names),
        identifiable=identifiable,
        non_identifiable=non_identifiable,
        no_effect=no_effect,
        rank=len(identifiable),
        regrouping=regrouping,
        condition_number=condition,
        sines=sines,
        rank_tol=rank_tol,
        null_tol=null_tol,
        order=order,
    )


def base_values(
    identifiability: Identifiability, values: dict[str, float], nominal: dict[str, float]
) -> dict[str, float]:
    """The base parameters a calibration estimates for a robot with parameter ``values``
    when the dropped parameters stay at their ``nominal`` values (eq. 5, to first order):
    each kept value plus the regrouped deviations of the dropped ones."""
    return {
        name: values[name]
        + sum(
            coef * (values[dropped] - nominal[dropped])
            for dropped, coef in identifiability.regrouping[name].items()
        )
        for name in identifiability.identifiable
    }
