"""The one DGM per kind that a problem of several terms evaluates (`_measurements.term_models`)
against each term's rows computed alone."""

from __future__ import annotations

import jax
import numpy as np
from props_support import THREE_TOOL_ARM

import jaxcal
from jaxcal._measurements import weighted_rows
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data


def test_one_dgm_per_kind_gives_each_terms_own_rows_and_jacobian():
    """A problem of two position terms, a pose term, an unknown plane, points with a known
    distance and a ball bar: the stacked rows and their W from the batched DGM equal each
    term's rows computed alone."""
    arm = jaxcal.robot_from_dict(THREE_TOOL_ARM)
    rng = np.random.default_rng(24)
    real = perturb(arm, ErrorScale(1e-3, 1e-3), rng)
    terms = []
    for method, tools in (
        ("position", [0, 2]), ("position", [1]), ("pose", [1]), ("plane-unknown", [2]),
        ("point", [0, 1]), ("distance", [2]),
    ):  # fmt: skip
        data, planes = simulate_data(real, arm, method, 12, rng, Noise(sensor=1e-4), tools=tools)
        if method == "plane-unknown":
            terms.append(jaxcal.plane_term(arm, data.joints, planes, True, tools=data.tools))
        elif method == "point":
            terms.append(
                jaxcal.point_term(
                    arm, data.joints, data.ids, tools=data.tools, distances={(0, 1): 0.05}
                )
            )
        elif method == "distance":
            start = (0.3, 0.2, 0.1, 0.0)
            terms.append(jaxcal.distance_term(arm, data.joints, data.targets[:, 0], start))
        else:
            build = jaxcal.position_term if method == "position" else jaxcal.pose_term
            terms.append(build(arm, data.joints, data.targets, tools=data.tools))
    problem = jaxcal.Problem(arm.structure, tuple(terms))
    x = problem.initial_vector(real)

    def alone(x):
        unknowns, params = problem.split(x)
        return jax.numpy.concatenate(
            [
                weighted_rows(arm.structure, params, u, t)
                for t, u in zip(terms, unknowns, strict=True)
            ]
        )

    np.testing.assert_allclose(problem.data_residuals(x), alone(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        jax.jacfwd(problem.data_residuals)(x), jax.jacfwd(alone)(x), rtol=0, atol=1e-13
    )
