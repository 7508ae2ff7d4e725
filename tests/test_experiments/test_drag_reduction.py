"""The main job (experiments.drag_reduction) and the power task on a coarse grid.

The refusals of bad input, the resume rules and the Python API's checks are in
test_learning_runs.py."""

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
from runhelp import COARSE_TASK, wake_cache

from agents import checkpoint
from agents.settings import SettingsError
from experiments import drag_reduction, kalman_ablation, power_gain
from experiments.flowrl import training
from experiments.flowrl.experiment import Experiment
from experiments.flowrl.progress import ProgressBar
from experiments.flowrl.reference import REFERENCE_POINTS, STATIC_SOURCE
from experiments.flowrl.settings import CHUNK_BUDGET_S, STEP_COST_S, Settings
from jaxflow import brinkman, static
from jaxflow.bodies import BandOverlapWarning
from jaxflow.wake import developed_wake

ROOT = pathlib.Path(__file__).resolve().parents[2]
# runhelp.COARSE_TASK: 9 actions per episode, the late window t >= 1.75 its last 3.
SMALL = [
    *COARSE_TASK,
    "--updates",
    "10",
    "--hidden",
    "16",
    "16",
    "--no-progress",
]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    with wake_cache(tmp_path_factory.mktemp("wake")) as path:
        yield path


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
    assert config["command"] == "experiments.drag_reduction"
    assert config["settings"]["reward"] == "drag" and config["devices"]
    assert config["packages"]["jax"] and config["task"]["n_actions"] == 9
    assert config["task"]["steps_per_action"] == 7  # dt 0.12/7 at 8 cells per D
    assert config["state"]["status"] == "finished" and config["state"]["done"] == 3
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert [(int(r["episode"]), int(r["seed"])) for r in rows] == [
        (e, s) for e in (1, 2, 3) for s in (0, 1)
    ]
    # Evaluations after episodes 2 and 3 (the last); none after episode 1.
    for key in ("eval_return", "eval_cd_late_mean", "eval_eps2_late_std"):
        assert [np.isnan(float(r[key])) for r in rows[::2]] == [True, False, False]
    with np.load(run_dir / "traces" / "episode_002.npz") as d:
        assert d["cd"].shape == (2, 9) and d["eps"].shape == (2, 9, 2)
        assert np.abs(d["eps"]).max() <= 5.0 + 1e-5
        # The late window t >= t_start + t_settle = 1.75: the last 3 actions.
        in_late = d["t"] >= 1.75 - 1e-9
        assert in_late.sum() == 3
        late = d["cd"][:, in_late]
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
        # The deterministic evaluation's late window is the training episode's.
        np.testing.assert_allclose(
            float(row["eval_cd_late_mean"]),
            d["eval_cd"][0, in_late].mean(),
            rtol=1e-5,
        )
    summary = json.loads((run_dir / "summary.json").read_text())
    ref = summary["reference"]
    assert ref["target_cd_95"] == pytest.approx(2.0 - 0.95 * 2.0)
    assert len(ref["first_episode_reaching_95"]) == 2
    # The evaluation per episode (None where none ran) and its 95 % episode.
    assert summary["eval_cd_late_mean"][0] == [None, None]
    assert summary["eval_cd_late_mean"][2] == pytest.approx(
        [float(r["eval_cd_late_mean"]) for r in rows[4:6]], rel=1e-5
    )
    assert len(ref["first_eval_episode_reaching_95"]) == 2
    assert summary["final_eval_cd_late_per_seed"] == summary["eval_cd_late_mean"][2]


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


#: A fixed-seed main job's metrics.csv as the code wrote it before the experiments
#: layer was rebuilt (wall times left out): the move must not change a number.
REFERENCE_METRICS = ROOT / "tests" / "data" / "main_job_small_metrics.csv"


def test_a_fixed_seed_main_job_gives_the_committed_metrics(cache, tmp_path):
    run_dir = tmp_path / "run"
    argv = [*SMALL, "--episodes", "3", "--seeds", "2", "--eval-every", "2",
            "--seed", "3", "--run-dir", str(run_dir)]
    assert drag_reduction.main(argv) == 0
    with REFERENCE_METRICS.open() as f:
        expected = list(csv.DictReader(f))
    with (run_dir / "metrics.csv").open() as f:
        got = list(csv.DictReader(f))
    assert len(got) == len(expected) == 6
    for want, have in zip(expected, got, strict=True):
        assert (have["episode"], have["seed"]) == (want["episode"], want["seed"])
        for key, value in want.items():
            np.testing.assert_allclose(
                float(have[key]), float(value), rtol=1e-5, atol=1e-6,
                err_msg=f"episode {want['episode']} seed {want['seed']} {key}",
            )


def test_resume_refuses_other_settings_naming_the_field(cache, tmp_path, capsys):
    run_dir = tmp_path / "r"
    drag_reduction.main([*SMALL, "--episodes", "1", "--run-dir", str(run_dir)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        drag_reduction.main(
            [*SMALL, "--episodes", "1", "--lr", "1e-3", "--resume", str(run_dir)]
        )
    assert err.value.code == 2
    assert "--lr is 0.0001 in the run folder but 0.001 here" in capsys.readouterr().err
    # --resume alone takes the stored settings (a finished run: redraws, trains no more)
    assert drag_reduction.main(["--resume", str(run_dir), "--no-progress"]) == 0
    assert "the run is finished (1 of 1 episodes)" in capsys.readouterr().out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["settings"]["cells_per_d"] == 8 and summary["episodes_done"] == 1
    with pytest.raises(SystemExit) as err:  # a second run into the same folder
        drag_reduction.main([*SMALL, "--episodes", "1", "--run-dir", str(run_dir)])
    assert err.value.code == 2
    assert f"use --resume {run_dir}" in capsys.readouterr().err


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
        t_settle=0.75,
        case="I",
        sensor_noise=0.5,
        episodes=1,
        batch_size=8,
        updates=10,
        hidden=(16, 16),
    )
    exp = Experiment(settings, progress=False)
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
    assert config["command"] == "experiments.power_gain"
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
    per_call = chunk * 16 * 5 * STEP_COST_S[2]
    assert per_call <= CHUNK_BUDGET_S
    assert n_chunks * chunk - 417 < n_chunks
    assert Settings(chunk=1000).auto_chunk(417, 16) == 417


def test_kalman_ablation_runs_the_three_cases(cache, tmp_path, capsys, monkeypatch):
    """One run folder of the ablation holding a full run folder per case; the two
    reference points measured once for the three; a resume of the finished ablation
    computes nothing."""
    monkeypatch.chdir(tmp_path)  # no runs/sweep-paper here
    out = tmp_path / "ablation"
    args = [*SMALL, "--episodes", "2", "--seeds", "2", "--sensor-noise", "1.0"]
    assert kalman_ablation.main([*args, "--run-dir", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("no static sweep of this flow") == 1
    result = json.loads((out / "ablation.json").read_text())
    assert [c["case"] for c in result["cases"]] == ["I", "II", "III"]
    assert (out / "ablation.png").is_file()
    manifest = json.loads((out / "config.json").read_text())
    assert manifest["command"] == "experiments.kalman_ablation"
    assert manifest["state"]["status"] == "finished"
    assert manifest["state"]["done"] == 3 and manifest["state"]["unit"] == "cases"
    expected = {
        "I": ("drag-lift", "kalman"),
        "II": ("drag-lift", "none"),
        "III": ("drag", "kalman"),
    }
    cd0 = set()
    for case, (reward, filt) in expected.items():
        config = json.loads((out / f"case-{case}" / "config.json").read_text())
        assert config["command"] == "experiments.drag_reduction"
        assert config["state"]["status"] == "finished"
        assert (config["settings"]["reward"], config["settings"]["filter"]) == (
            reward, filt)
        assert config["settings"]["sensor_noise"] == 1.0
        summary = json.loads((out / f"case-{case}" / "summary.json").read_text())
        assert "measured once for the three cases" in summary["reference"]["source"]
        cd0.add(summary["reference"]["cd0"])
        assert not (out / f"case-{case}" / "reference_points.json").exists()
    assert len(cd0) == 1 and (out / "reference_points.json").is_file()
    assert "| III |" in printed

    # the finished ablation resumed: tables and figures again, nothing trained
    def computed(*a, **k):
        raise AssertionError("computed on the resume of a finished ablation")


    monkeypatch.setattr(training, "Experiment", computed)
    monkeypatch.setattr(static, "make_batch_runner", computed)
    assert kalman_ablation.main(["--resume", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("the run is finished") == 3 and "| III |" in printed


def test_a_newcomers_run_without_a_sweep_measures_its_own_reference(
    cache, tmp_path, monkeypatch, capsys
):
    """The README's first command on a fresh clone: no runs/sweep-* anywhere, so the
    run measures Cd0 and the corner point itself, records where they came from, draws
    them, lists every figure, and warns about the overlapping bands once."""
    import warnings


    monkeypatch.chdir(tmp_path)  # no runs/sweep-paper here
    monkeypatch.setattr(brinkman, "_WARNED", set())  # as in a fresh process
    phases = []
    phase = ProgressBar.phase
    monkeypatch.setattr(
        ProgressBar,
        "phase",
        lambda self, p, e: (phases.append((p, e)), phase(self, p, e)),
    )
    run_dir = tmp_path / "run"
    args = [*SMALL, "--batch", "8", "--episodes", "2", "--run-dir", str(run_dir)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default", BandOverlapWarning)
        assert drag_reduction.main(args) == 0
    out = capsys.readouterr()
    overlap = [w for w in caught if issubclass(w.category, BandOverlapWarning)]
    assert len(overlap) == 1, [str(w.message) for w in overlap]
    note = str(overlap[0].message)
    assert "\n" not in note and "see VALIDATION.md" in note
    assert "main/control1 (gap 0.20 cells)" in note
    assert (out.out + out.err).count("smoothing bands overlap") <= 1
    assert out.out.count("no static sweep of this flow") == 1

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["warnings"] == [note]
    ref = summary["reference"]
    assert ref["source"] == STATIC_SOURCE
    assert np.isfinite(ref["cd0"]) and np.isfinite(ref["cd_star"])
    assert ref["eps_star"] == [-5.0, 5.0]
    assert len(ref["first_episode_reaching_95"]) == 1
    # The same two points run one at a time, straight from the static sweep's code.
    flow = Settings(
        cells_per_d=8, t_start=1.0, t_end=2.0, t_settle=0.75, batch_size=8
    ).flow_config()
    n_settle, n_average = (int(round(t / flow.dt)) for t in (5.0, 10.0))
    direct = static.make_batch_runner(flow, n_settle, n_average, 400)
    wake = developed_wake(flow, 1.0, progress=False)
    for rotation, value in (([0, 0, 0], ref["cd0"]), ([0, -5, 5], ref["cd_star"])):
        cd = direct(wake, np.array([rotation], float))["cd_mean"][0]
        assert value == pytest.approx(float(cd), rel=1e-4, abs=1e-5)

    pngs = {str(p) for p in run_dir.glob("*.png")}
    assert "vorticity_episode_001.png" in {pathlib.Path(p).name for p in pngs}
    assert pngs <= set(summary["figures"]) and pngs
    printed = out.out.strip().splitlines()
    assert printed[-1] == f"summary: {run_dir / 'summary.json'}"
    assert printed[-2].startswith("figures: learning_curve.png")
    assert "vorticity_episode_001.png" in printed[-2]
    assert any("seed 0: " in line for line in printed)
    # The trainer announced each phase: acting, then the updates (the buffer holds a
    # batch of 8 after the first episode's 9 actions).
    assert phases == [("acting", 1), ("updates", 1), ("acting", 2), ("updates", 2)]

    # A resume finds the two points in the run folder and does not measure again.
    stored = (run_dir / REFERENCE_POINTS).read_text()
    assert drag_reduction.main(["--resume", str(run_dir), "--no-progress"]) == 0
    assert "no static sweep" not in capsys.readouterr().out
    assert (run_dir / REFERENCE_POINTS).read_text() == stored
    again = json.loads((run_dir / "summary.json").read_text())["reference"]
    assert (again["cd0"], again["cd_star"]) == (ref["cd0"], ref["cd_star"])


def test_progress_bar_counts_actions_and_names_the_phase():
    from types import SimpleNamespace

    exp = SimpleNamespace(
        task=SimpleNamespace(n_actions=9),
        train_config=SimpleNamespace(steps_per_call=4),
    )
    bar = ProgressBar(Settings(episodes=3), exp, 0, enabled=True)
    assert bar.total == bar.bar.total == 3 * 9
    assert bar.post["phase"] == "compiling"
    bar.phase("acting", 1)
    assert bar.post["phase"] == "compiling"  # the first chunk has not returned
    logs = {"cd": np.ones((1, 4)), "cl": np.zeros((1, 4))}
    for j in range(3):  # 4 + 4 + 1 actions
        bar.chunk("train", j, logs)
        assert bar.post["phase"] == "acting"
    assert bar.bar.n == 9
    bar.phase("updates", 1)
    assert bar.post["phase"].startswith("updates")
    bar.phase("acting", 2)
    assert bar.post["phase"] == "acting"
    bar.close()
    with_eval = Settings(episodes=3, eval_every=2)  # evaluations after 2 and 3
    resumed = ProgressBar(with_eval, exp, 2, enabled=True)
    assert resumed.total == (3 + 2) * 9 and resumed.bar.n == (2 + 1) * 9
    resumed.phase("evaluation", 3)
    assert resumed.post["phase"].startswith("evaluation")
    resumed.close()
