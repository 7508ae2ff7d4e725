"""Observed order and Richardson extrapolation with unequal refinement ratios, and the
cylinder convergence study's table and resumption."""

import json

import numpy as np
import pytest

from experiments import convergence
from jaxflow.diagnostics import observed_order, richardson


@pytest.mark.parametrize("p", [0.8, 1.0, 1.5, 2.0, 3.0])
@pytest.mark.parametrize("cells", [(16, 24, 32), (24, 32, 48), (16, 32, 48)])
def test_observed_order_and_richardson_recover_a_power_law(p, cells):
    h = 1.0 / np.array(cells, float)
    f = 1.34 + 0.9 * h**p
    q = observed_order(h, f)
    assert q == pytest.approx(p, abs=1e-6)
    assert richardson(h, f, q) == pytest.approx(1.34, abs=1e-9)


def test_observed_order_of_an_oscillating_sequence_is_nan():
    assert np.isnan(observed_order([1 / 16, 1 / 24, 1 / 32], [1.5, 1.4, 1.45]))
    assert np.isnan(observed_order([1 / 16, 1 / 24, 1 / 32], [1.5, 1.5, 1.5]))


def test_observed_order_needs_refinement():
    with pytest.raises(ValueError, match="h1 > h2 > h3"):
        observed_order([1 / 24, 1 / 16, 1 / 32], [1.0, 1.1, 1.2])


def _result(n, cd):
    main = {"cd_mean": cd, "cl_amplitude": 0.3, "strouhal": 0.165, "cl_mean": 0.0}
    return {"config": {"dt": 0.3 / n, "immersion": "bdim"},
            "bodies": {"total": {"main": main},
                       "pressure": {"main": dict(main, cd_mean=cd - 0.3)}}}


def test_table_orders_follow_the_rows():
    cells = [16, 24, 32, 48]
    cd = {n: 1.34 + 5.0 / n**2 for n in cells}
    out = convergence.table({n: _result(n, cd[n]) for n in cells})
    assert [r["cells_per_d"] for r in out["rows"]] == cells
    assert [o["cells"] for o in out["orders"]] == [[16, 24, 32], [24, 32, 48]]
    for o in out["orders"]:
        assert o["cd_order"] == pytest.approx(2.0, abs=1e-6)
        assert o["cd_extrapolated"] == pytest.approx(1.34, abs=1e-9)
        assert o["cd_pressure_extrapolated"] == pytest.approx(1.04, abs=1e-9)


def test_study_runs_writes_and_resumes(tmp_path, capsys):
    args = ["--re", "100", "--cells", "6,4,8", "--t-end", "0.6", "--average-from",
            "0.3", "--out", str(tmp_path)]
    out = convergence.main(args)
    assert [r["cells_per_d"] for r in out["rows"]] == [4, 6, 8]
    assert all(np.isfinite(r["cd"]) and r["cd"] > 0 for r in out["rows"])
    stored = json.loads((tmp_path / "convergence.json").read_text())
    assert stored["rows"] == out["rows"] and stored["immersion"] == "bdim"
    stamp = (tmp_path / "n6.json").stat().st_mtime_ns
    again = convergence.main(args)  # resumes: nothing is rerun
    assert (tmp_path / "n6.json").stat().st_mtime_ns == stamp
    assert again["rows"] == out["rows"]
    assert "Cd order" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--cells", "16,x"], "comma-separated"),
    (["--cells", "2,4,8"], ">= 4"),
    (["--t-end", "10", "--average-from", "20"], "average-from"),
])
def test_bad_options_are_refused(tmp_path, argv, message, capsys):
    with pytest.raises(SystemExit):
        convergence.main(argv + ["--out", str(tmp_path)])
    assert message in capsys.readouterr().err
