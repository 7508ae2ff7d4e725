"""Checkpoint: exact round trips, atomic writes, bit-identical resume."""

import json
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization
from probe_env import ProbeEnv, ProbeParams

from agents import buffer as replay
from agents import checkpoint
from agents.td3 import TD3Config, TD3Params, seed_keys
from agents.trainer import TrainConfig, make_trainer, train_loop

CFG = TD3Config(obs_dim=2, action_dim=1, hidden=(16, 16), batch_size=32, capacity=100)
HP = TD3Params(learning_rate=1e-3)
T = 20  # steps per probe episode
# The generic trainer, one seed, on a linear probe: s' = 0.9 s + 0.1 a, r = -|s'|^2.
TRAINER = make_trainer(
    ProbeEnv(T, obs_dim=2, action_dim=1),
    ProbeParams(),
    CFG,
    TrainConfig(horizon=T, n_seeds=1, n_updates=10),
)
TD3 = TRAINER.td3


def _run(state, episodes):
    """The trainer's host loop: act, store, update once the buffer holds a batch."""
    return train_loop(TRAINER, HP, state, n_episodes=state["episode"] + episodes)


def _fresh(seed=0):
    keys = seed_keys(jax.random.PRNGKey(seed), 1)
    return {"carry": TRAINER.init(keys), "episode": 0, "history": {}}


def _one_seed(tree):
    """Seed 0's slice; the shared (unbatched) counters stay as they are."""
    return jax.tree.map(lambda x: x[0] if x.ndim else x, tree)


def test_roundtrip_is_exact_and_typed_keys_survive(tmp_path):
    carry = _run(_fresh(), 1)["carry"]
    state, buf = _one_seed(carry.agent), _one_seed(carry.buffer)
    assert int(buf.size) == T
    tree = {
        "agent": state,
        "buffer": buf,
        "raw_key": jax.random.PRNGKey(5),
        "typed_key": jax.random.key(7),
        "episode": 12,
        "params": HP,
    }
    checkpoint.save(tmp_path, tree, metadata={"episode": 12})
    template = {
        "agent": TD3.init(jax.random.PRNGKey(99)),
        "buffer": replay.init(CFG.capacity, 2, 1),
        "raw_key": jax.random.PRNGKey(0),
        "typed_key": jax.random.key(0),
        "episode": 0,
        "params": TD3Params(),
    }
    back = checkpoint.restore(tmp_path, template)
    assert back["episode"] == 12 and isinstance(back["episode"], int)
    np.testing.assert_array_equal(
        jax.random.key_data(back["typed_key"]), jax.random.key_data(tree["typed_key"])
    )
    # Same random stream from the restored typed key.
    np.testing.assert_array_equal(
        jax.random.normal(back["typed_key"], (3,)),
        jax.random.normal(tree["typed_key"], (3,)),
    )
    del back["typed_key"], tree["typed_key"]
    chex.assert_trees_all_equal(back, tree, strict=False)
    assert checkpoint.read_metadata(tmp_path) == {"episode": 12}


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path, monkeypatch):
    checkpoint.save(tmp_path, {"x": jnp.arange(3)})
    checkpoint.save(tmp_path, {"x": jnp.arange(3) + 10})  # overwrite
    assert sorted(os.listdir(tmp_path)) == [checkpoint.FILENAME]

    # A crash before the rename leaves the previous checkpoint intact.
    def boom(*_):
        raise OSError("disk gone")

    monkeypatch.setattr(checkpoint.os, "replace", boom)
    with pytest.raises(OSError):
        checkpoint.save(tmp_path, {"x": jnp.arange(3) - 5})
    monkeypatch.undo()
    back = checkpoint.restore(tmp_path, {"x": jnp.zeros(3, jnp.int32)})
    np.testing.assert_array_equal(back["x"], [10, 11, 12])


def test_restore_rejects_mismatch(tmp_path):
    checkpoint.save(tmp_path, {"x": jnp.zeros(3)})
    with pytest.raises(ValueError):
        checkpoint.restore(tmp_path, {"x": jnp.zeros(4)})
    with pytest.raises(ValueError):
        checkpoint.restore(tmp_path, {"y": jnp.zeros(3)})
    with pytest.raises(FileNotFoundError):
        checkpoint.restore(tmp_path / "missing", {"x": jnp.zeros(3)})


def test_resume_is_bit_identical(tmp_path):
    straight = _run(_fresh(), 6)
    half = _run(_fresh(), 3)
    checkpoint.save(tmp_path, half)
    resumed = _run(checkpoint.restore(tmp_path, _fresh(seed=123)), 3)
    assert resumed["episode"] == straight["episode"] == 6
    # Every parameter, moment, buffer slot, key and counter matches exactly.
    chex.assert_trees_all_equal(resumed, straight)
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 2))
    agent = _one_seed(resumed["carry"].agent)
    np.testing.assert_array_equal(
        TD3.act(agent, obs), TD3.act(_one_seed(straight["carry"].agent), obs)
    )
    # Gated: updates after episodes 2 to 6 (40 >= 32 transitions), 10 each.
    assert int(straight["carry"].agent.step) == 50


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["online", "episodic"])
def test_experiment_resume_is_bit_identical(tmp_path, protocol):
    """The gymnax experiment stopped after 2 episodes and resumed equals a run that
    never stopped (agent, buffer, keys, counters, evaluations)."""
    pytest.importorskip("gymnax")
    from experiments import td3_gymnax

    common = [
        "--env", "Pendulum-v1", "--seeds", "2", "--protocol", protocol,
        "--episodes", "4", "--hidden", "16", "16", "--batch", "32",
        "--max-steps", "20", "--eval-every", "1", "--eval-episodes", "2",
        "--warmup-episodes", "1", "--no-progress",
        *(["--updates", "8"] if protocol == "episodic" else []),
    ]  # fmt: skip
    straight, parted = tmp_path / "straight", tmp_path / "parted"
    ja_path, jb_path = tmp_path / "straight.json", tmp_path / "parted.json"
    td3_gymnax.main([*common, "--run-dir", str(straight), "--json", str(ja_path)])
    td3_gymnax.main([*common, "--run-dir", str(parted), "--stop-after", "2"])
    assert json.loads((parted / "config.json").read_text())["state"]["done"] == 2
    td3_gymnax.main([*common, "--resume", str(parted), "--json", str(jb_path)])
    # The raw saved state dicts, leaf by leaf: every bit of agent, buffer, keys.
    a, b = (
        serialization.msgpack_restore((p / checkpoint.FILENAME).read_bytes())
        for p in (straight, parted)
    )
    chex.assert_trees_all_equal(a, b)
    ja, jb = (json.loads(p.read_text()) for p in (ja_path, jb_path))
    assert ja["eval_return"] == jb["eval_return"]
    assert ja["train_return"] == jb["train_return"]
    assert ja["final_eval_per_seed"] == jb["final_eval_per_seed"]
