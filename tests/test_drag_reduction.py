"""The main job (experiments.drag_reduction) and the power task on a coarse grid."""

import csv
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import chex
import jax
import numpy as np
import pytest
from flax import serialization

from agents import checkpoint
from experiments import drag_reduction, flow_control, power_gain
from experiments.flow_control import Settings, SettingsError

ROOT = pathlib.Path(__file__).resolve().parents[1]
# 8 cells per D (128 x 64), 1 D/U of control from t = 1: 9 actions per episode.
SMALL = [
    "--cells-per-d",
    "8",
    "--t-start",
    "1",
    "--t-end",
    "2",
    "--batch",
    "32",
    "--updates",
    "10",
    "--hidden",
    "16",
    "16",
    "--no-progress",
]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("wake")
    old = os.environ.get("JAXFLOW_CACHE")
    os.environ["JAXFLOW_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("JAXFLOW_CACHE")
    else:
        os.environ["JAXFLOW_CACHE"] = old


def cli(args, **kw):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "experiments.drag_reduction", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        **kw,
    )


def test_run_folder_holds_everything_the_issue_lists(cache, tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "summary.json").write_text(
        json.dumps(
            {
                "cd0": 2.0,
                "best": {"eps1": -5.0, "eps2": 5.0, "cd": 0.0, "cl": 0.0},
            }
        )
    )
    run_dir = tmp_path / "run"
    assert (
        drag_reduction.main(
            [
                *SMALL,
                "--episodes",
                "3",
                "--seeds",
                "2",
                "--eval-every",
                "2",
                "--run-dir",
                str(run_dir),
                "--reference",
                str(sweep),
            ]
        )
        == 0
    )
    names = {p.name for p in run_dir.iterdir()}
    assert {
        "config.json",
        "metrics.csv",
        "summary.json",
        "checkpoint.msgpack",
        "learning_curve.png",
        "traces.png",
        "vorticity_episode_001.png",
        "vorticity_episode_003.png",
        "traces",
    } <= names
    config = json.loads((run_dir / "config.json").read_text())
    assert config["settings"]["reward"] == "drag" and config["devices"]
    assert config["package_version"] and config["task"]["n_actions"] == 9
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert [(int(r["episode"]), int(r["seed"])) for r in rows] == [
        (e, s) for e in (1, 2, 3) for s in (0, 1)
    ]
    # Evaluations after episodes 2 and 3 (the last); none after episode 1.
    assert [np.isnan(float(r["eval_return"])) for r in rows[::2]] == [
        True,
        False,
        False,
    ]
    with np.load(run_dir / "traces" / "episode_002.npz") as d:
        assert d["cd"].shape == (2, 9) and d["eps"].shape == (2, 9, 2)
        assert np.abs(d["eps"]).max() <= 5.0 + 1e-5
        # The late window of the short episode is its last quarter (t >= 6 is out).
        late = d["cd"][:, 9 - 2 :]
        row = rows[2]
        np.testing.assert_allclose(
            float(row["cd_late_mean"]), late[0].mean(), rtol=1e-5
        )
        np.testing.assert_allclose(
            float(row["cd_all_mean"]), d["cd"][0].mean(), rtol=1e-5
        )
        np.testing.assert_allclose(
            float(row["return"]), d["reward"][0].sum(), rtol=1e-5
        )
        # Reward -sgn(Cd) Cd^2 of the observed (noise-free, unfiltered) drag.
        np.testing.assert_allclose(
            d["reward"], -np.sign(d["cd"]) * d["cd"] ** 2, rtol=1e-5
        )
    summary = json.loads((run_dir / "summary.json").read_text())
    ref = summary["reference"]
    assert ref["target_cd_95"] == pytest.approx(2.0 - 0.95 * 2.0)
    assert len(ref["first_episode_reaching_95"]) == 2


def kill_after_first_checkpoint(args, limit=120.0):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.drag_reduction", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    meta = pathlib.Path(args[args.index("--run-dir") + 1]) / checkpoint.METADATA
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit and proc.poll() is None:
        if meta.is_file():
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    return proc.returncode


def _leaves(path):
    raw = serialization.msgpack_restore((path / checkpoint.FILENAME).read_bytes())
    raw["history"].pop("wall_s")
    return raw


def _metrics_without_wall(path):
    rows = list(csv.DictReader(open(path / "metrics.csv")))
    for r in rows:
        r.pop("wall_s")
    return rows


def test_kill_9_then_resume_continues_bit_for_bit(cache, tmp_path):
    args = [
        *SMALL,
        "--t-end",
        "3",
        "--episodes",
        "5",
        "--seeds",
        "2",
        "--updates",
        "300",
    ]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    assert cli([*args, "--run-dir", str(straight)], timeout=600).returncode == 0
    assert kill_after_first_checkpoint([*args, "--run-dir", str(killed)]) == -9
    episode = checkpoint.read_metadata(killed)["episode"]
    assert 1 <= episode < 5
    out = cli([*args, "--resume", str(killed)], timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    chex.assert_trees_all_equal(_leaves(straight), _leaves(killed))
    assert _metrics_without_wall(straight) == _metrics_without_wall(killed)
    for e in range(1, 6):
        name = f"traces/episode_{e:03d}.npz"
        with np.load(straight / name) as a, np.load(killed / name) as b:
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k])


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--episodes", "0"], "episodes must be >= 1"),
        (["--seeds", "0"], "seeds must be >= 1"),
        (["--eval-every", "0"], "eval_every must be >= 1"),
        (["--preset", "nope"], "preset must be one of"),
        (["--case", "IV"], "case must be one of"),
        (["--case", "I", "--reward", "drag"], "--case sets the reward"),
        (["--sensor-noise", "-1"], "sensor_noise must be"),
        (["--t-end", "0.5"], "t_end must be after"),
        (["--cells-per-d", "0"], "cells_per_d must be >= 1"),
        (["--eps-max", "6"], "eps_max must be"),
        (["--lr", "nan"], "learning_rate must be"),
    ],
)
def test_bad_input_gets_one_line_and_status_2(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as err:
        drag_reduction.main([*SMALL, "--run-dir", str(tmp_path / "r"), *extra])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert not (tmp_path / "r").exists()  # nothing was written or computed


def test_run_folder_problems_are_refused(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    for extra, message in [
        (["--run-dir", str(blocker / "sub")], "not writable"),
        (["--resume", str(not_a_run)], "not a run folder"),
    ]:
        with pytest.raises(SystemExit) as err:
            drag_reduction.main([*SMALL, *extra])
        assert err.value.code == 2
        assert message in capsys.readouterr().err


def test_resume_refuses_other_settings_naming_the_field(cache, tmp_path, capsys):
    run_dir = tmp_path / "r"
    drag_reduction.main([*SMALL, "--episodes", "1", "--run-dir", str(run_dir)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        drag_reduction.main(
            [*SMALL, "--episodes", "1", "--lr", "1e-3", "--resume", str(run_dir)]
        )
    assert err.value.code == 2
    assert "'learning_rate'" in capsys.readouterr().err
    # --resume alone takes the stored settings (a finished run: redraws, trains no more)
    assert drag_reduction.main(["--resume", str(run_dir), "--no-progress"]) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["settings"]["cells_per_d"] == 8 and summary["episodes_done"] == 1
    with pytest.raises(SystemExit):  # a second run into the same folder
        drag_reduction.main([*SMALL, "--episodes", "1", "--run-dir", str(run_dir)])


def test_cases_set_reward_and_filter():
    assert (Settings(case="I").reward, Settings(case="I").filter) == (
        "drag-lift",
        "kalman",
    )
    assert (Settings(case="II").reward, Settings(case="II").filter) == (
        "drag-lift",
        "none",
    )
    assert (Settings(case="III").reward, Settings(case="III").filter) == (
        "drag",
        "kalman",
    )
    with pytest.raises(SettingsError, match="one_action"):
        Settings(reward="power")


def test_kalman_case_filters_the_observation(cache, tmp_path):
    settings = Settings(
        cells_per_d=8,
        t_start=1.0,
        t_end=2.0,
        case="I",
        sensor_noise=0.5,
        episodes=1,
        batch_size=32,
        updates=10,
        hidden=(16, 16),
    )
    exp = flow_control.Experiment(settings, progress=False)
    assert exp.env_params.kf.q == pytest.approx(0.25)
    assert exp.flow_params.cl_weight == pytest.approx(0.1)
    assert exp.flow_params.obs_noise == pytest.approx(0.5)
    obs, state = exp.env.reset(jax.random.key(0), exp.env_params)
    # The filter starts at x0 = 0 with gain P-/(P- + R) = 1.25 / 12.25.
    raw = exp.base_env.wake_coefficients
    assert abs(float(obs[0])) < 0.15 * float(raw[0]) + 0.5


def test_power_gain_measures_cd0_and_rewards_eta(cache, tmp_path):
    run_dir = tmp_path / "p"
    assert (
        power_gain.main(
            [
                *SMALL,
                "--episodes",
                "2",
                "--run-dir",
                str(run_dir),
                "--json",
                str(tmp_path / "p.json"),
            ]
        )
        == 0
    )
    summary = json.loads((tmp_path / "p.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    cd0, c_f = summary["cd0"], config["env_params"]["c_f"]
    assert 0.5 < cd0 < 4.0
    assert c_f == pytest.approx(0.027 / 62.5 ** (1 / 7), rel=1e-6)  # Re_d 62.5
    assert config["settings"]["explore_std"] == pytest.approx(0.01)
    with np.load(run_dir / "traces" / "episode_002.npz") as d:
        eps = d["eps"]
        np.testing.assert_allclose(eps[..., 0], -eps[..., 1], rtol=1e-6)
        friction = c_f * np.pi * 0.125 * np.abs(eps).__pow__(3).sum(-1)
        np.testing.assert_allclose(
            d["reward"], (cd0 - d["cd"]) - friction, rtol=1e-4, atol=1e-5
        )
    assert (run_dir / "power_gain.png").is_file()
    assert len(summary["eta_late_mean"]) == 2


def test_automatic_chunks_keep_calls_short():
    s = Settings(seeds=5)
    chunk = s.auto_chunk(417, 16)
    n_chunks = -(-417 // chunk)
    per_call = chunk * 16 * 5 * flow_control.STEP_COST_S[2]
    assert per_call <= flow_control.CHUNK_BUDGET_S and n_chunks * chunk - 417 < n_chunks
    assert Settings(chunk=1000).auto_chunk(417, 16) == 417


def test_two_forced_cpu_devices_share_the_seeds(cache, tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    run_dir = tmp_path / "two"
    out = subprocess.run(
        [sys.executable, "-m", "experiments.drag_reduction", *SMALL, "--episodes", "2",
         "--seeds", "2", "--run-dir", str(run_dir)],
        cwd=ROOT, capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    config = json.loads((run_dir / "config.json").read_text())
    assert len(config["devices"]) == 2
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert len(rows) == 4 and all(np.isfinite(float(r["cd_all_mean"])) for r in rows)


def test_kalman_ablation_runs_the_three_cases(cache, tmp_path, capsys):
    from experiments import kalman_ablation

    out = tmp_path / "ablation"
    args = [*SMALL, "--episodes", "2", "--seeds", "2", "--sensor-noise", "1.0"]
    assert kalman_ablation.main([*args, "--out", str(out)]) == 0
    result = json.loads((out / "ablation.json").read_text())
    assert [c["case"] for c in result["cases"]] == ["I", "II", "III"]
    assert (out / "ablation.png").is_file()
    expected = {
        "I": ("drag-lift", "kalman"),
        "II": ("drag-lift", "none"),
        "III": ("drag", "kalman"),
    }
    for case, (reward, filt) in expected.items():
        config = json.loads((out / f"case-{case}" / "config.json").read_text())
        assert (config["settings"]["reward"], config["settings"]["filter"]) == (
            reward, filt)
        assert config["settings"]["sensor_noise"] == 1.0
    assert "| III |" in capsys.readouterr().out
