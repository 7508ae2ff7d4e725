"""Read Lily-Pad's restart snapshots (``.bdim``) into a :class:`FlowState`.

Format (as Lily-Pad writes them, e.g. the ``init.bdim`` restart file of the authors'
published client): line 1 the time and line 2 the time step, both in grid units
(cells / U); then one ``u, v, p`` line per cell of the ``(nx + 2) x (ny + 2)`` array
with one ghost layer, x index slowest. Lily-Pad's MAC layout puts
``u[i, j]`` on the left face of cell ``(i, j)`` and ``v[i, j]`` on its bottom face, so
with the ghosts dropped the faces line up with ``jaxflow.grid`` directly.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxflow.solver import FlowState


def read_bdim(path, nx: int, ny: int, cells_per_d: int, dtype=jnp.float32) -> FlowState:
    """The snapshot at ``path`` on an ``nx x ny`` grid with ``cells_per_d`` cells per D.

    Velocities are in U already; the pressure is in rho U^2; time is converted to D/U.
    """
    with open(path) as f:
        t_cells = float(f.readline())
        f.readline()  # dt, in cells / U
        data = np.loadtxt(f, delimiter=",")
    if data.shape != ((nx + 2) * (ny + 2), 3):
        raise ValueError(
            f"{path}: expected {(nx + 2) * (ny + 2)} rows of u, v, p for a {nx} x {ny} "
            f"grid with ghosts, found {data.shape[0]} rows of {data.shape[1]}"
        )
    u, v, p = (data[:, k].reshape(nx + 2, ny + 2) for k in range(3))
    return FlowState(
        u=jnp.asarray(u[1 : nx + 2, 1 : ny + 1], dtype),
        v=jnp.asarray(v[1 : nx + 1, 1 : ny + 2], dtype),
        p=jnp.asarray(p[1 : nx + 1, 1 : ny + 1], dtype),
        t=jnp.asarray(t_cells / cells_per_d, dtype),
        n=jnp.asarray(0, jnp.int32),
    )
