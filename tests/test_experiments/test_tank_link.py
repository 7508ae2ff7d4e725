"""Both protocols end to end: real servers in subprocesses on loopback, the
emulator's surrogate tank, tiny networks (the README's tank commands, shortened).

* protocol T: ``experiments.tank_drag_reduction`` trains against the emulator paced
  at a speed-up; the emulator killed mid-tow stops the run with a clear error, and
  ``--resume`` against a restarted tank finishes it;
* protocol A: the emulator's lab client drives ``agents.serve`` in the voltage mode.
"""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import servers

from experiments.flowrl.records import read_metrics
from jaxflow.tank import calibration as tcal

SHORT_TOW = ["--tow-s", "3", "--still-s", "0.5"]  # 25 live steps
TINY = ["--hidden", "16", "16", "--batch", "16", "--updates", "20"]


def _experiment(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "experiments.tank_drag_reduction", *args],
        cwd=servers.ROOT,
        env=servers.clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _metrics(path):
    return read_metrics(path)


def test_protocol_t_trains_against_the_paced_emulator(tmp_path):
    log = tmp_path / "tank.jsonl"
    with servers.emulator(
        "--speedup", "5", *SHORT_TOW, "--reset-s", "1", "--log", str(log)
    ) as tank:
        run = tmp_path / "run"
        done = _experiment(
            "--tank", tank.url, "--episodes", "2", *TINY, "--run-dir", str(run),
            "--no-progress",
        )
    assert done.returncode == 0, done.stderr[-3000:]
    rows = _metrics(run / "metrics.csv")
    assert [r["episode"] for r in rows] == [1, 2]
    cd = [r["cd_all_mean"] for r in rows]
    assert all(0.5 < c < 2.0 for c in cd)  # the surrogate's map spans 0.72 .. 1.70
    summary = json.loads((run / "summary.json").read_text())
    assert summary["episodes_done"] == 2 and summary["tank"]["protocol"] == "T1"
    for name in ("learning_curve.png", "traces.png", "seed-0/checkpoint.msgpack"):
        assert (run / name).is_file(), name
    tows = [json.loads(x) for x in (run / "seed-0/tows.jsonl").read_text().splitlines()]
    assert [t["status"] for t in tows] == ["ok", "ok"]
    events = [json.loads(x) for x in log.read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert "watchdog" not in kinds and kinds.count("start_episode") == 2
    # The next tow started only once the carriage was back (1 s / 5 = 0.2 s).
    back = [e["wall"] for e in events if e["event"] == "carriage_back"]
    starts = [e["wall"] for e in events if e["event"] == "start_episode"]
    assert starts[1] >= back[0]


def test_tank_killed_mid_tow_then_resume_finishes(tmp_path):
    run = tmp_path / "run"
    tank = servers.emulator("--speedup", "1", "--tow-s", "5", "--still-s", "0.5",
                            "--reset-s", "0").ready()
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.tank_drag_reduction", "--tank", tank.url,
         "--episodes", "2", *TINY, "--run-dir", str(run), "--no-progress"],
        cwd=servers.ROOT, env=servers.clean_env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.time() + 240
        while not (run / "seed-0" / "checkpoint.json").is_file():
            assert time.time() < deadline and proc.poll() is None, proc.stderr.read()
            time.sleep(0.2)
        time.sleep(2.0)  # well into the second tow (4.5 s live)
        tank.kill()
        out, err = proc.communicate(timeout=120)
    finally:
        tank.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err[-3000:]
    assert "lost the tank" in err and "--resume" in err
    assert len(_metrics(run / "seed-0" / "metrics.csv")) == 1  # nothing of tow 2
    with servers.emulator("--lockstep", *SHORT_TOW) as tank:  # another rig
        done = _experiment("--resume", str(run), "--tank", tank.url, "--no-progress")
    assert done.returncode == 2 and "tow_s is 3.0" in done.stderr
    with servers.emulator("--lockstep", "--tow-s", "5", "--still-s", "0.5") as tank:
        done = _experiment("--resume", str(run), "--tank", tank.url, "--no-progress")
    assert done.returncode == 0, done.stderr[-3000:]
    rows = _metrics(run / "metrics.csv")
    assert [r["episode"] for r in rows] == [1, 2]


def test_protocol_a_lab_client_drives_the_agent_server(tmp_path):
    cal = tmp_path / "calibration.txt"
    np.savetxt(cal, tcal.example_calibration())
    agent_dir = tmp_path / "agent"
    with servers.agent_server(
        "--run-dir", str(agent_dir), "--case", "I", "--calibration", str(cal),
        "--hidden", "16", "16", "--batch", "16", "--capacity", "2000",
    ) as agent:
        done = subprocess.run(
            [sys.executable, "-m", "jaxflow.tank", "--drive-agent",
             agent.url, "--episodes", "2", "--mode", "voltage", "--calibration",
             str(cal), "--updates", "20", "--lockstep", *SHORT_TOW],
            cwd=servers.ROOT, env=servers.clean_env(), capture_output=True,
            text=True, timeout=300,
        )
        assert done.returncode == 0, done.stderr[-3000:]
    episodes = [json.loads(x) for x in done.stdout.splitlines() if x.startswith("{")]
    assert [e["kind"] for e in episodes] == ["train", "train"]
    assert all(e["steps"] == 25 for e in episodes)
    assert (agent_dir / "checkpoints" / "episode_0002").is_dir()
    assert len((agent_dir / "metrics.csv").read_text().splitlines()) == 3
    record = np.load(agent_dir / "episodes" / "episode_0002.npz")
    # The agent saw the emulator's forces through the calibration and the tare:
    # the mean measured drag is on the surrogate's map (0.72 .. 1.70) despite noise.
    assert 0.3 < float(np.mean(record["unfiltered_state"][:, 0])) < 2.2


@pytest.mark.parametrize("bad", [["--task", "lift"], ["--case", "IV"], []])
def test_bad_options_exit_2(bad, tmp_path):
    args = bad + (["--tank", "http://127.0.0.1:1/"] if bad else [])
    done = _experiment(*args, "--run-dir", str(tmp_path / "r"), timeout=120)
    assert done.returncode == 2
    assert "error:" in done.stderr
