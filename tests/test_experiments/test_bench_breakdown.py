"""``python -m experiments.benchmark breakdown`` on a tiny grid (issue 19, section 1):
the parts of the step, the solve's pieces, the kernel count and the repeatability
check, as printed and as JSON."""

import json
import math

import jax.numpy as jnp
import numpy as np

from experiments import benchmark
from experiments.bench import breakdown

TINY = ["--cells-per-d", "8", "--domain", "8x4", "--steps", "4", "--repeats", "2"]


def test_tiny_breakdown_writes_every_part(tmp_path, capsys):
    out = tmp_path / "breakdown.json"
    result = benchmark.main(["breakdown", *TINY, "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["grid"] == [64, 32]
    assert result["step_ms"] > 0 and result["bare_solve_ms"] > 0
    assert set(result["parts_ms"]) == set(breakdown.PARTS)
    assert set(result["solve_ms"]) == set(breakdown.SOLVE_PIECES)
    assert all(v > 0 for v in result["solve_ms"].values())
    assert all(math.isfinite(v) for v in result["parts_ms"].values())
    assert result["kernels"].get("fft") == 4  # two solves: rfft2 and irfft2 each
    for r in result["repeatability"].values():
        assert 0 <= r["differing"] < r["calls"]
    printed = capsys.readouterr().out
    assert "pressure solves" in printed and "bare" in printed


def test_repeatability_counts_a_changing_call():
    calls = iter(range(100))

    def drifting():
        return jnp.asarray([float(next(calls))])

    r = breakdown.repeatability(drifting, (), 4)
    assert r == {"calls": 4, "differing": 3, "max_abs_difference": 3.0}
    r = breakdown.repeatability(lambda: np.ones(3), (), 5)
    assert r["differing"] == 0 and r["max_abs_difference"] == 0.0
