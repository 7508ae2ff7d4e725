"""Static control: constant rotation rates held from a given flow state, and the
mean forces over a window after a settling time.

Fan et al. (2020) §3.1, Fig. 2: each point of the static map holds constant
``(eps1, eps2)`` from the developed wake, lets the wake adjust, then averages the main
cylinder's drag and lift. :func:`make_batch_runner` measures a batch of such points in
one vmapped rollout; the window a point uses by default is ``paper.T_SETTLE`` of
settling, then :data:`T_AVERAGE` of averaging.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.config import FlowConfig
from jaxflow.solver import Forces, check_finite, make_rollout

#: Length of a static point's averaging window (D/U), after its settling.
T_AVERAGE = 10.0
#: Solver steps per jit call of a batch (the host reads the forces between calls).
CHUNK = 400


def make_batch_runner(config: FlowConfig, n_settle: int, n_average: int, chunk: int):
    """``run(wake, rotations) -> stats`` for a batch of constant rotations.

    Every flow of the batch starts from ``wake``; returns per flow the mean and standard
    deviation of the main cylinder's Cd and Cl (total force) and the mean pressure-only
    Cd, Cl over the ``n_average`` steps after ``n_settle`` steps; with several bodies,
    each other body's mean Cd (``cd_<name>``) and the bodies' summed mean Cd and Cl
    (``cd_all``, ``cl_all``).
    """
    if n_average < 1 or n_settle < 0:
        raise ValueError(
            f"need n_average >= 1 and n_settle >= 0 steps, got {n_average}, {n_settle}"
        )
    total = n_settle + n_average
    rollouts = {}

    def rollout(n):
        if n not in rollouts:
            rollouts[n] = jax.jit(jax.vmap(make_rollout(config, n)))
        return rollouts[n]

    def run(wake, rotations, on_progress=None):
        b = rotations.shape[0]
        states = jax.tree.map(lambda x: jnp.stack([x] * b), wake)
        rot = jnp.asarray(rotations, wake.u.dtype)
        sums = np.zeros((b, 6))  # cd, cd^2, cl, cl^2, cd pressure, cl pressure
        per_body = np.zeros((b, len(config.bodies), 2))  # (cd, cl) of each body
        done = 0
        while done < total:
            n = min(chunk, total - done)
            t0 = float(wake.t) + done * config.dt
            states, forces = rollout(n)(states, rot)
            f = jax.device_get(forces)
            for k in range(b):
                check_finite(Forces(f.total[k], f.pressure[k]), t0, config.dt)
            keep = np.arange(done, done + n) >= n_settle
            if keep.any():
                cd = 2 * f.total[:, keep, 0, 0]
                cl = 2 * f.total[:, keep, 0, 1]
                sums[:, 0] += cd.sum(1)
                sums[:, 1] += (cd**2).sum(1)
                sums[:, 2] += cl.sum(1)
                sums[:, 3] += (cl**2).sum(1)
                sums[:, 4] += 2 * f.pressure[:, keep, 0, 0].sum(1)
                sums[:, 5] += 2 * f.pressure[:, keep, 0, 1].sum(1)
                per_body += 2 * f.total[:, keep].sum(1)
            done += n
            if on_progress:
                on_progress(n)
        m = sums / n_average
        mb = per_body / n_average
        stats = {
            "cd_mean": m[:, 0],
            "cd_std": np.sqrt(np.maximum(m[:, 1] - m[:, 0] ** 2, 0)),
            "cl_mean": m[:, 2],
            "cl_std": np.sqrt(np.maximum(m[:, 3] - m[:, 2] ** 2, 0)),
            "cdp_mean": m[:, 4],
            "clp_mean": m[:, 5],
        }
        if len(config.bodies) > 1:
            for k, body in enumerate(config.bodies[1:], start=1):
                stats[f"cd_{body.name}"] = mb[:, k, 0]
            stats["cd_all"] = mb[..., 0].sum(1)
            stats["cl_all"] = mb[..., 1].sum(1)
        return stats

    return run
