"""``experiments.bench.gpu`` on the CPU: the reduced path runs on a tiny grid, the
defaults follow the device, bad values are one line, big batches are skipped."""

import argparse
import json
import math

import jax
import pytest

from agents.settings import SettingsError
from experiments.bench import gpu

#: A 64 x 32 grid and a job of 2 x 50 actions whose updates start in episode 1.
TINY = ["--cells-per-d", "8", "--domain", "8x4", "--steps", "4", "--repeats", "2"]
TINY_JOB = [
    *("--seeds-list", "2", "--t-start", "1", "--t-end", "7"),
    *("--batch", "32", "--updates", "5", "--hidden", "8", "8", "--no-progress"),
]

cpu_only = pytest.mark.skipif(
    jax.default_backend() != "cpu", reason="the CPU path (jax finds an accelerator)"
)


def parse(argv):
    return gpu.add_arguments(argparse.ArgumentParser()).parse_args(argv)


def positive(x) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0


@cpu_only
def test_the_cpu_path_measures_every_batch_and_the_job(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JAXFLOW_CACHE", str(tmp_path / "cache"))
    result = gpu.run(parse([*TINY, "--batches", "1,2", *TINY_JOB]))
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("no GPU found (jax's backend is cpu)")
    assert result["backend"] == "cpu" and result["gpu"] is False
    assert result["device"]["platform"] == "cpu" and result["reduced"] == {}
    assert result["grid"] == [64, 32] and result["cells"] == 64 * 32
    assert positive(result["one_flow"]["ns_per_cell_step"])
    assert [r["batch"] for r in result["batches"]] == [1, 2]
    for row in result["batches"]:
        assert row["status"] == "ok"
        for k in ("ns_per_cell_step", "ns_per_cell_step_min", "cell_steps_per_s"):
            assert positive(row[k]), (k, row)
        assert positive(row["over_one_flow"])
        # the aggregate throughput is the per-flow cost's inverse
        assert row["cell_steps_per_s"] == pytest.approx(1e9 / row["ns_per_cell_step"])
        assert f"batch {row['batch']:4d}" in out
    assert positive(result["memory"]["per_flow_bytes"] * 1.0)
    (job,) = result["episodes"]
    assert job["seeds"] == 2 and job["status"] == "ok"
    # batch 32 <= 50 actions: episode 1 compiles everything, episode 2 is timed
    assert job["episodes"] == 2 and job["first_update_episode"] == 1
    assert job["timed_episodes"] == [2] and len(job["episode_wall_s"]) == 2
    assert job["episode_s"] == job["episode_wall_s"][1] and positive(job["episode_s"])
    text = json.dumps(result, allow_nan=False)
    assert json.loads(text) == result


def test_the_defaults_follow_the_device():
    args = parse([])
    values, reduced = gpu.resolve(args, "gpu")
    assert values == gpu.GPU_DEFAULTS and reduced == {}
    values, reduced = gpu.resolve(args, "cpu")
    assert values == gpu.CPU_DEFAULTS
    assert reduced["batches"] == {"cpu": [1, 8], "gpu": [1, 8, 64, 256]}
    assert set(reduced) == set(gpu.GPU_DEFAULTS)
    # typed values are kept, on either device, and are no reduction
    args = parse(["--batches", "4", "--t-end", "130", "--batch", "512"])
    values, reduced = gpu.resolve(args, "cpu")
    assert values["batches"] == (4,) and values["t_end"] == 130.0
    assert values["batch"] == 512 and set(reduced) == {"seeds_list", "steps"}


@cpu_only
def test_the_plan_times_the_first_episode_after_the_compiling_ones():
    plan = gpu.check(parse([]))  # the CPU defaults: 50 actions, batch 32
    assert plan["backend"] == "cpu" and plan["gpu"] is False
    assert plan["values"]["episodes"] == 2 and plan["first_update_episode"] == 1
    # the paper's episode: 417 actions, batch 512, updates (and their compile) in
    # episode 2, so episode 3 is the first one timed
    plan = gpu.check(parse(["--t-end", "130", "--batch", "512"]))
    assert plan["values"]["episodes"] == 3 and plan["first_update_episode"] == 2
    assert "t_end" not in plan["reduced"] and "batches" in plan["reduced"]
    plan = gpu.check(parse(["--only", "episodes"]))
    assert set(plan["reduced"]) == {"seeds_list", "t_end", "batch"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--batches", "1,0"], "--batches: every value must be >= 1 flow, got 1,0"),
        (["--batches", "8,8"], "--batches: a value is given twice"),
        (["--seeds-list", "5,-1"], "--seeds-list: every value must be >= 1 seed"),
        (
            ["--episodes", "1", "--t-end", "86", "--batch", "32"],
            "--episodes 1 times no episode: episode 1 compiles",
        ),
        (
            ["--episodes", "2", "--t-end", "130", "--batch", "512"],
            "the critic updates start, and compile, in episode 2",
        ),
        (["--t-end", "84"], "no late window"),
    ],
)
def test_bad_values_are_one_line_before_anything_compiles(argv, message, monkeypatch):
    def compiled(*_):
        raise AssertionError("compiled before the values were checked")

    monkeypatch.setattr(gpu, "memory_probe", compiled)
    with pytest.raises(SettingsError) as err:
        gpu.run(parse(["--cells-per-d", "8", "--domain", "8x4", *argv]))
    assert message in str(err.value) and "\n" not in str(err.value)


@cpu_only
def test_a_batch_too_big_for_the_device_is_skipped(monkeypatch):
    # one flow needs 1 MB; the device has 2 MB, of which 80 % may be used
    monkeypatch.setattr(gpu, "flow_bytes", lambda *_: (10**6, "a test's"))
    monkeypatch.setattr(gpu, "device_memory", lambda _: (2 * 10**6, "a test's"))
    args = parse([*TINY, "--batches", "1,2,64", "--only", "cell-steps"])
    result = gpu.run(args)
    assert result["episodes"] == [] and result["memory"]["free_bytes"] == 2 * 10**6
    assert positive(result["one_flow"]["ns_per_cell_step"])
    ok, *skipped = result["batches"]
    assert ok["batch"] == 1 and positive(ok["ns_per_cell_step"])
    for row, need in zip(skipped, ("1.9 MiB", "61.0 MiB"), strict=True):
        assert row["ns_per_cell_step"] is None
        assert row["status"] == (
            f"skipped: needs ~{need}, the device has 1.9 MiB (limit 80% of it)"
        )
    json.dumps(result, allow_nan=False)
