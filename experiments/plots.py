"""Figures shared by the experiments (matplotlib, no screen needed)."""

from __future__ import annotations

import pathlib
import sys

import numpy as np

from jaxflow.operators import vorticity


def pyplot():
    """``matplotlib.pyplot`` for figures written to files.

    Selects the Agg backend (no screen needed) unless pyplot is imported already: a
    caller that chose a backend first, such as a notebook with the inline backend,
    keeps it, so its own figures still show after a call here. The figures made here
    are saved and closed, so they never show on their own.
    """
    if "matplotlib.pyplot" not in sys.modules:
        import matplotlib

        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_vorticity(state, config, path, limit: float = 5.0):
    """Vorticity of ``state`` with the bodies drawn in; saved to ``path``."""
    plt = pyplot()


    w = np.asarray(vorticity(state.u, state.v, config.h))
    x, y = config.grid.nodes()
    fig, ax = plt.subplots(figsize=(10, 10 * config.height / config.length + 0.6))
    mesh = ax.pcolormesh(
        x, y, w, cmap="RdBu_r", vmin=-limit, vmax=limit, shading="auto"
    )
    for b in config.bodies:
        ax.add_patch(plt.Circle((b.x, b.y), b.r, color="0.3"))
    ax.set_aspect("equal")
    ax.set_xlabel("x / D")
    ax.set_ylabel("y / D")
    ax.set_title(f"vorticity, t = {float(state.t):.2f} D/U, Re {config.re:g}")
    fig.colorbar(mesh, ax=ax, shrink=0.8, label="omega D / U")
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
