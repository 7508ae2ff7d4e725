"""Long physics validation against the literature (``pytest -m slow``; minutes each).

Numbers and resolutions are recorded in VALIDATION.md with the commands that made them.
"""

import numpy as np
import pytest

from jaxflow.config import paper, published_code, single_cylinder
from jaxflow.diagnostics import coefficients, recirculation_length, strouhal
from jaxflow.wake import run_from_rest

pytestmark = pytest.mark.slow


def run_single(re, cells_per_d, dt, t_end, average_from):
    cfg = single_cylinder(re=re, cells_per_d=cells_per_d, dt=dt)
    forces = []
    state = run_from_rest(
        cfg, t_end, progress=False, record=lambda f: forces.append(f.total)
    )
    cd, cl = coefficients(np.concatenate(forces)[int(average_from / dt) :])
    return cfg, state, cd[:, 0], cl[:, 0]


def test_re40_steady_drag_and_recirculation():
    """Literature (Dennis & Chang 1970; Fornberg 1980; Tritton 1959): Cd 1.50-1.60,
    recirculation length 2.1-2.3 D."""
    dt = round(0.8 * single_cylinder(re=40, cells_per_d=24, dt=1e-4).max_stable_dt, 6)
    cfg, state, cd, cl = run_single(40.0, 24, dt, 60.0, 50.0)
    assert 1.50 <= cd.mean() <= 1.65
    assert np.std(cl) < 1e-2  # steady
    assert 2.0 <= recirculation_length(state.u, cfg.grid, cfg.bodies[0]) <= 2.5


def test_re100_shedding_drag_and_strouhal():
    """Literature (Williamson 1996; Park et al. 1998): Cd 1.33-1.36, St 0.164-0.166."""
    cfg, _, cd, cl = run_single(100.0, 32, 0.009375, 200.0, 120.0)
    assert 1.30 <= cd.mean() <= 1.45
    assert 0.155 <= strouhal(cl, cfg.dt) <= 0.175


@pytest.mark.parametrize("preset", [paper, published_code])
def test_paper_flow_drag_along_the_antidiagonal(preset):
    """Fan et al. (2020) Fig. 2 trend: mean Cd falls as eps2 = -eps1 grows; Cl ~ 0.

    With the paper's gap (g/D = 0.025) the fall is monotonic; with the published code's
    g/D = 0.2 moderate rates first raise the drag (VALIDATION.md), so only the end
    points are compared there.
    """
    from jaxflow.wake import developed_wake

    cfg = preset()
    wake = developed_wake(cfg, 80.0, progress=False)
    means = []
    for eps in (0.0, 2.5, 5.0):
        forces = []
        run_from_rest(
            cfg,
            95.0,
            rotation=[0.0, -eps, eps],
            progress=False,
            state=wake,
            record=lambda f, acc=forces: acc.append(f.total),
        )
        cd, cl = coefficients(np.concatenate(forces)[int(5.0 / cfg.dt) :])
        means.append((cd[:, 0].mean(), cl[:, 0].mean()))
    cds = [m[0] for m in means]
    if cfg.name == "paper":
        assert cds[0] > cds[1] > cds[2]
        assert all(abs(m[1]) < 0.1 for m in means[1:])
    else:
        assert cds[2] < 0.5 * cds[0]
