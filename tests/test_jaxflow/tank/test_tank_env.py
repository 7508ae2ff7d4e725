"""The tank environment (protocol T client) under the generic trainer, against an
in-process fake tank with known forces and scripted faults (tests/fake_tank.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fake_tank import serve

from agents import checkpoint
from agents.td3 import TD3Config, TD3Params
from agents.trainer import TrainConfig, make_trainer, train_loop
from jaxflow.envs.wrappers import FilteredParams, KalmanFilterObservation
from jaxflow.tank.client import TankAborted, TankLinkLost
from jaxflow.tank.env import make_tank_env

TD3 = dict(obs_dim=2, hidden=(8, 8), batch_size=8, capacity=500)


def _trainer(env, params=None, n_updates=5):
    params = env.default_params if params is None else params
    cfg = TrainConfig(
        horizon=env.n_actions, n_updates=n_updates, log_keys=("cd", "cl", "eps")
    )
    tc = TD3Config(action_dim=env.num_actions, **TD3)
    return make_trainer(env, params, tc, cfg)


def _state(trainer):
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    return {"carry": trainer.init(keys), "episode": 0, "history": {}}


def test_trainer_drives_the_tank_tow_by_tow():
    tank, url = serve()
    env = make_tank_env(url, spare_s=0.0)
    assert env.n_actions == 15  # (2.0 - 0.5) s at 10 Hz
    trainer = _trainer(env)
    state = _state(trainer)
    assert tank.episode == 0  # building and initialising touch no tank
    results = []
    train_loop(
        trainer,
        TD3Params(),
        state,
        n_episodes=3,
        eval_every=2,
        eval_key=jax.random.PRNGKey(1),
        on_episode=lambda s, r: results.append(r),
    )
    # 3 training tows and 2 evaluation tows (after episodes 2 and 3), nothing more:
    # the compile-ahead dry run never reached the tank.
    assert tank.episode == 5
    assert tank.steps == 5 * 20  # 5 still + 15 live intervals per tow
    logs = results[0].logs
    assert logs["cd"].shape == (1, 15)
    # What the agent saw is what the tank answered to the command it sent.
    cmds = np.array([c[2:] for c in tank.commands if c[0] == 1])
    eps = logs["eps"][0] / 3.66
    np.testing.assert_allclose(eps, cmds, atol=1e-6)
    np.testing.assert_allclose(
        logs["cd"][0], 1.0 - 0.3 * (cmds[:, 1] - cmds[:, 0]) / 2, atol=1e-6
    )
    # The drag-lift reward of the simulated task, on the tank's coefficients.
    cd, cl = logs["cd"][0], logs["cl"][0]
    np.testing.assert_allclose(
        logs["reward"][0], -np.sign(cd) * cd**2 - 0.1 * cl**2, rtol=1e-5
    )
    assert results[1].evaluation is not None


def test_kalman_filter_wraps_the_tank():
    tank, url = serve()
    env = KalmanFilterObservation(make_tank_env(url, spare_s=0.0))
    params = FilteredParams(env=env.env.default_params)
    trainer = _trainer(env, params)
    results = []
    train_loop(
        trainer, TD3Params(), _state(trainer), n_episodes=1,
        on_episode=lambda s, r: results.append(r),
    )
    assert tank.episode == 1 and results[0].logs["cd"].shape == (1, 15)


def test_more_than_one_tank_is_refused_with_the_reason():
    _, url = serve()
    env = make_tank_env(url)
    cfg = TrainConfig(horizon=env.n_actions, n_seeds=2, n_updates=5)
    trainer = make_trainer(env, env.default_params, TD3Config(action_dim=2, **TD3), cfg)
    state = {"carry": trainer.init(jax.random.split(jax.random.PRNGKey(0), 2)),
             "episode": 0, "history": {}}
    with pytest.raises(TypeError, match="cannot be vmapped over 2.*one tank"):
        train_loop(trainer, TD3Params(), state, n_episodes=1)


def test_watchdog_abort_raises_after_the_call_and_stores_nothing(tmp_path):
    tank, url = serve()
    tank.abort_at = (2, 7)
    env = make_tank_env(url, spare_s=0.0)
    trainer = _trainer(env)
    state = _state(trainer)
    with pytest.raises(TankAborted, match="watchdog.*episode 2, live step 7") as err:
        train_loop(trainer, TD3Params(), state, n_episodes=3, run_dir=tmp_path)
    assert (err.value.episode, err.value.step) == (2, 7)
    # The last checkpoint is episode 1's, with only its 15 transitions.
    assert checkpoint.read_metadata(tmp_path)["episode"] == 1
    restored = checkpoint.restore(tmp_path, _state(trainer))
    assert int(restored["carry"].buffer.size) == 15
    # The aborted tow was ended, so the tank takes the next one.
    assert tank.state in ("idle", "aborted")
    tank.state = "idle"
    env.client.call("tank.start_episode")


def test_a_late_step_costs_a_spare_interval_not_the_tow():
    tank, url = serve(tow_s=4.0)  # 35 live intervals
    env = make_tank_env(url, spare_s=1.0)
    assert env.n_actions == 25
    tank.late_at = (1, 5)  # the tank's clock loses one interval at live step 5
    trainer = _trainer(env)
    results = []
    train_loop(
        trainer, TD3Params(), _state(trainer), n_episodes=1,
        on_episode=lambda s, r: results.append(r),
    )
    assert results[0].logs["cd"].shape == (1, 25)
    # Without the spare the same lateness ends the tow early: an aborted episode.
    tank2, url2 = serve(tow_s=4.0)
    tank2.late_at = (1, 5)
    env2 = make_tank_env(url2, spare_s=0.0)
    trainer2 = _trainer(env2)
    with pytest.raises(TankAborted, match="ended after 34 of 35 live steps"):
        train_loop(trainer2, TD3Params(), _state(trainer2), n_episodes=1)


def test_lost_link_retries_then_names_the_tank(tmp_path):
    tank, url = serve()
    env = make_tank_env(url, retries=2, backoff_s=0.01)
    trainer = _trainer(env)

    def cut(state, result):
        tank.server.shutdown()
        tank.server.server_close()

    with pytest.raises(TankLinkLost, match="failed 3 times.*--resume"):
        train_loop(
            trainer, TD3Params(), _state(trainer), n_episodes=2, run_dir=tmp_path,
            on_episode=cut,
        )
    assert checkpoint.read_metadata(tmp_path)["episode"] == 1


def test_step_outputs_have_the_declared_types():
    _, url = serve()
    env = make_tank_env(url)
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), env.default_params)
    step = jax.jit(env.step)
    obs, state, r, term, trunc, info = step(
        jax.random.PRNGKey(1), state, jnp.array([2.0, jnp.nan]), env.default_params
    )
    assert obs.dtype == jnp.float32 and obs.shape == (2,)
    assert int(info["n_clipped"]) == 2 and not bool(info["failed"])
    np.testing.assert_allclose(info["eps"], [3.66, 0.0])  # clipped, NaN -> 0
