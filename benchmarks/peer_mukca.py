"""The MUKCa source's own method, rewritten here, against jaxcal on the same measured Pandas.

    .venv/bin/python benchmarks/peer_mukca.py [--realdata ../shared/realdata] [--json FILE]

Why: jaxcal does not reach the issue's 0.30 mm held-out target on the shared MUKCa files.
This script asks whether the source's formulation would: it calibrates each training position
the way the MUKCa paper describes (Franzese et al., arXiv 2503.12584) and scores both robots on
the other positions with one metric computed here in NumPy, independently of jaxcal.

The source's formulation (written from its description, not its code):

* the URDF's six origin coordinates (xyz, rpy) of every revolute joint are free, and so is the
  ball centre's offset in the last frame (over-parametrised: no rank analysis);
* the objective, per training position, is the two sockets' point spreads, weighted by their
  counts, sum_s sum_i |p_i - mean_s|^2 / (N_0 + N_1), plus (|mean_0 - mean_1| - 0.05 m)^2, plus
  an L2 regulariser 1e-4 x (number of positions) x the squared origin changes;
* solved here by Levenberg-Marquardt from the URDF's values (the source uses IPOPT).

jaxcal's side is the README's setting: `--method point --distance 0,1,0.05 --prior
length=0.002,angle=0.005`. The metric is the README's: the mean distance of each predicted ball
centre to the mean of its socket, averaged over the held-out positions, and the distance of the
two socket means.
"""

from __future__ import annotations

import glob
import json
import time
import xml.etree.ElementTree as ET
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from real_data import PANDA_PRIOR, real_data_parser

import jaxcal

SOCKETS = 0.05  # m between the two sockets of the artefact
REGULARISER = 1e-4  # the source's L2 weight (m^2 and rad^2 alike)
BASE_LINK, BALL_LINK = "panda_link0", "ball_link"


def urdf_chain(path: Path) -> list[dict]:
    """The joints from the base link to the ball (each: name, type, xyz, rpy)."""
    joints = {}
    for joint in ET.parse(path).getroot().iter("joint"):
        origin = joint.find("origin")
        joints[joint.find("child").get("link")] = {
            "name": joint.get("name"),
            "type": joint.get("type"),
            "parent": joint.find("parent").get("link"),
            "xyz": [float(v) for v in origin.get("xyz").split()],
            "rpy": [float(v) for v in origin.get("rpy").split()],
        }
    chain, link = [], BALL_LINK
    while link != BASE_LINK:
        chain.append(joints[link])
        link = joints[link]["parent"]
    return chain[::-1]


def rotation(roll, pitch, yaw):
    """URDF's fixed-axis rpy: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (jnp.cos, jnp.sin))
    return jnp.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


class Model:
    """The URDF chain with the free origins as one vector (6 per revolute joint, then the
    ball's xyz); every other joint fixed at its URDF origin. Revolute axes are z (the Panda's)."""

    def __init__(self, chain):
        self.chain = chain
        self.free = [j for j in chain if j["type"] == "revolute"]
        nominal = [j["xyz"] + j["rpy"] for j in self.free] + [chain[-1]["xyz"]]
        self.nominal = np.concatenate([np.asarray(v, dtype=np.float64) for v in nominal])
        # The regulariser's rows: the joint origins (the ball offset is not regularised).
        self.regularised = np.arange(6 * len(self.free))

    def ball(self, x, q):
        rotation_, position = jnp.eye(3), jnp.zeros(3)
        k = 0
        for joint in self.chain[:-1]:
            if joint["type"] == "revolute":
                o = x[6 * k : 6 * k + 6]
                turn = rotation(o[3], o[4], o[5]) @ rotation(0.0, 0.0, q[k])
                position = position + rotation_ @ o[:3]
                rotation_ = rotation_ @ turn
                k += 1
            else:
                position = position + rotation_ @ jnp.asarray(joint["xyz"])
                rotation_ = rotation_ @ rotation(*joint["rpy"])
        return position + rotation_ @ x[-3:]


def socket_stats(points: np.ndarray, sockets: np.ndarray) -> tuple[float, float]:
    """(mean distance to the socket's mean, distance of the two socket means), NumPy."""
    means = [points[sockets == s].mean(axis=0) for s in (0, 1)]
    distances = np.concatenate(
        [np.linalg.norm(points[sockets == s] - means[s], axis=1) for s in (0, 1)]
    )
    return float(distances.mean()), float(np.linalg.norm(means[0] - means[1]))


def mukca_fit(model: Model, q: np.ndarray, sockets: np.ndarray, iterations: int = 100):
    """The source's objective as least squares, minimised by Levenberg-Marquardt."""
    balls = jax.vmap(model.ball, in_axes=(None, 0))
    masks = [jnp.asarray(sockets == s) for s in (0, 1)]
    n = len(sockets)

    def rows(x):
        p = balls(x, jnp.asarray(q))
        out, means = [], []
        for mask in masks:
            mean = jnp.sum(jnp.where(mask[:, None], p, 0.0), axis=0) / jnp.sum(mask)
            means.append(mean)
            out.append(jnp.where(mask[:, None], p - mean, 0.0).ravel() / np.sqrt(n))
        out.append(jnp.atleast_1d(jnp.linalg.norm(means[0] - means[1]) - SOCKETS))
        out.append(np.sqrt(REGULARISER) * (x - model.nominal)[model.regularised])
        return jnp.concatenate(out)

    f, jac = jax.jit(rows), jax.jit(jax.jacfwd(rows))
    x = model.nominal.copy()
    r = np.asarray(f(x))
    cost, damping = r @ r, 1e-3
    for _ in range(iterations):
        j = np.asarray(jac(x))
        a, g = j.T @ j, j.T @ r
        while damping < 1e12:
            step = np.linalg.solve(a + damping * np.diag(np.diag(a) + 1e-12), -g)
            r_new = np.asarray(f(x + step))
            if r_new @ r_new < cost:
                x, r, cost, damping = x + step, r_new, r_new @ r_new, damping / 3.0
                break
            damping *= 4.0
        else:
            break
        if np.max(np.abs(step)) < 1e-12:
            break
    return x, jax.jit(balls)


def _peer_points(balls, x, q):
    return np.asarray(balls(x, jnp.asarray(q)))


def _jaxcal_points(robot, q):
    return np.asarray(jaxcal.terminal_point(robot, q))


def main(argv=None) -> int:
    parser = real_data_parser(__doc__.splitlines()[0])
    parser.add_argument("--robots", default="panda_1,panda_2")
    args = parser.parse_args(argv)
    jaxcal.configure_runtime(cache_dir=None)
    folder = Path(args.realdata) / "panda-mukca"
    model = Model(urdf_chain(folder / "panda_mukca.urdf"))
    robot = jaxcal.load_robot(folder / "panda_ball.toml")
    method = jaxcal.get_method("point")
    context = jaxcal.Context(distances={(0, 1): SOCKETS})
    prior = PANDA_PRIOR  # the README setting
    out = {}
    for name in args.robots.split(","):
        sets = {}
        for path in sorted(glob.glob(str(folder / name / "*.csv"))):
            data = jaxcal.load_data(path, robot, "point")
            sets[Path(path).stem] = (np.asarray(data.joints), np.asarray(data.ids), data)
        rows = []
        for train, (q, sockets, data) in sets.items():
            started = time.perf_counter()
            x, balls = mukca_fit(model, q, sockets)
            peer_seconds = time.perf_counter() - started
            result = jaxcal.calibrate(robot, method.build_term(robot, data, context), prior=prior)
            row = {"train": train, "jaxcal_status": result.status, "peer_seconds": peer_seconds}
            predictors = {
                "nominal": partial(_peer_points, balls, model.nominal),
                "peer": partial(_peer_points, balls, x),
                "jaxcal": partial(_jaxcal_points, result.robot),
            }
            for label, predict in predictors.items():
                held = [socket_stats(predict(qt), st) for k, (qt, st, _) in sets.items()
                        if k != train]  # fmt: skip
                row[label] = {
                    "train_mae": socket_stats(predict(q), sockets)[0],
                    "held_out_mae": float(np.mean([h[0] for h in held])),
                    "worst_mae": float(np.max([h[0] for h in held])),
                    "socket_min": float(np.min([h[1] for h in held])),
                    "socket_max": float(np.max([h[1] for h in held])),
                }
            rows.append(row)
            nominal = row["nominal"]["held_out_mae"]
            print(
                f"{name} {train:<13} held-out MAE nominal {nominal * 1e3:.2f}"
                f" | source's method {row['peer']['held_out_mae'] * 1e3:.3f} mm (sockets "
                f"{row['peer']['socket_min'] * 1e3:.2f}-{row['peer']['socket_max'] * 1e3:.2f})"
                f" | jaxcal {row['jaxcal']['held_out_mae'] * 1e3:.3f} mm (sockets "
                f"{row['jaxcal']['socket_min'] * 1e3:.2f}-{row['jaxcal']['socket_max'] * 1e3:.2f})",
                flush=True,
            )
        means = {
            k: float(np.mean([r[k]["held_out_mae"] for r in rows])) for k in ("peer", "jaxcal")
        }
        print(f"{name}: mean over training positions: source's method {means['peer'] * 1e3:.3f}"
              f" mm, jaxcal {means['jaxcal'] * 1e3:.3f} mm")  # fmt: skip
        out[name] = {"rows": rows, "mean_held_out_mae": means}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
