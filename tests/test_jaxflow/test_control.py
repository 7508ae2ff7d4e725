"""Gradient-based static control (jaxflow.control) on a tiny three-cylinder flow."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flows import tiny_three

from jaxflow.control import mean_drag_objective, optimise_static
from jaxflow.solver import initial_state, make_rollout


@pytest.fixture(scope="module")
def objective():
    cfg = tiny_three()
    s0 = initial_state(cfg, perturbation=0.1)
    s0, _ = jax.jit(make_rollout(cfg, 100))(s0, jnp.zeros(3))
    return mean_drag_objective(cfg, s0, n_settle=16, n_average=32, inner=16)


def test_objective_gradient_matches_finite_differences(objective):
    e = jnp.array([-1.0, 1.0])
    value, grad = objective(e)
    h = 2e-2  # float32: a step well above the rounding of a mean over 32 steps
    fd = np.array(
        [
            (objective(e.at[i].add(h))[0] - objective(e.at[i].add(-h))[0]) / (2 * h)
            for i in range(2)
        ]
    )
    assert np.all(np.abs(grad) > 1e-3)
    np.testing.assert_allclose(grad, fd, rtol=0.05)
    # Spinning the control cylinders outward-downstream (eps1 < 0 < eps2) cuts drag.
    assert grad[0] > 0 > grad[1]


def test_projected_adam_descends_and_stays_in_the_box(objective):
    steps = optimise_static(objective, 2.0, iterations=12, learning_rate=0.8)
    cds = [s.cd for s in steps]
    assert cds[-1] < cds[0] - 0.05
    eps = np.array([s.eps for s in steps])
    assert np.all(np.abs(eps) <= 2.0 + 1e-6)
    # The drag optimum of this layout is the corner (-2, 2) within the box: reached
    # exactly thanks to the projection.
    np.testing.assert_allclose(eps[-1], [-2.0, 2.0], atol=1e-6)
    # ... and there it stops: the projected step no longer moves the point, so the
    # corner is evaluated once.
    assert len(steps) < 12
    assert np.sum(np.all(np.abs(np.abs(eps) - 2.0) < 1e-6, axis=1)) == 1


def test_bad_input_is_refused(objective):
    with pytest.raises(ValueError, match="eps_max"):
        optimise_static(objective, -1.0)
    with pytest.raises(ValueError, match="n_average"):
        mean_drag_objective(tiny_three(), None, n_settle=1, n_average=0)


def test_gradient_control_cli_writes_its_run_folder(tmp_path, monkeypatch):
    import json

    from experiments import gradient_control

    monkeypatch.setenv("JAXFLOW_CACHE", str(tmp_path / "cache"))
    run = tmp_path / "run"
    rc = gradient_control.main(
        ["static", "--preset", "paper", "--cells-per-d", "8", "--t-start", "1",
         "--t-settle", "0.2", "--t-average", "0.4", "--iterations", "3",
         "--no-progress", "--run-dir", str(run)]
    )
    assert rc == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations"] == 3
    assert summary["gradient_over_forward_time"] > 1.0  # backward costs something
    lines = (run / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("iteration,eps1,eps2,cd") and len(lines) == 4
    assert (run / "gradient_static.png").is_file()
    manifest = json.loads((run / "config.json").read_text())
    assert manifest["command"] == "experiments.gradient_control static"
    assert manifest["state"]["status"] == "finished"
    with pytest.raises(SystemExit) as err:  # the start outside the box
        gradient_control.main(["static", "--eps1", "9", "--run-dir",
                               str(tmp_path / "other")])
    assert err.value.code == 2
    # A --reference that holds no sweep is refused before any solver work.
    with pytest.raises(SystemExit) as err:
        gradient_control.main(["static", "--reference", str(tmp_path / "none"),
                               "--run-dir", str(tmp_path / "other")])
    assert err.value.code == 2
    assert not (tmp_path / "other").exists()
