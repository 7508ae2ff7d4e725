"""Observed order and Richardson extrapolation with unequal refinement ratios, and the
cylinder convergence study's table and resumption."""

import json

import numpy as np
import pytest

from experiments import convergence
from experiments.validation import convergence as study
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
    out = study.table({n: _result(n, cd[n]) for n in cells})
    assert [r["cells_per_d"] for r in out["rows"]] == cells
    assert [o["cells"] for o in out["orders"]] == [[16, 24, 32], [24, 32, 48]]
    for o in out["orders"]:
        assert o["cd_order"] == pytest.approx(2.0, abs=1e-6)
        assert o["cd_extrapolated"] == pytest.approx(1.34, abs=1e-9)
        assert o["cd_pressure_extrapolated"] == pytest.approx(1.04, abs=1e-9)


def test_study_runs_writes_and_resumes(tmp_path, capsys):
    folder = tmp_path / "conv"
    args = ["--re", "100", "--cells-per-d", "10,8,12", "--domain", "9x6", "--t-end",
            "0.6", "--t-average", "0.3", "--no-progress"]
    out = convergence.main(args + ["--run-dir", str(folder)])
    assert [r["cells_per_d"] for r in out["rows"]] == [8, 10, 12]
    assert all(np.isfinite(r["cd"]) and r["cd"] > 0 for r in out["rows"])
    stored = json.loads((folder / "convergence.json").read_text())
    same = json.dumps  # the rows hold NaN (no Strouhal number in 0.3 D/U)
    assert same(stored["rows"]) == same(out["rows"]) and stored["immersion"] == "bdim"
    manifest = json.loads((folder / "config.json").read_text())
    assert manifest["command"] == "experiments.convergence"
    assert manifest["state"]["files"] == ["n10.json", "n12.json", "n8.json"]
    stamp = (folder / "n10.json").stat().st_mtime_ns
    again = convergence.main(["--resume", str(folder)])  # finished: nothing is rerun
    assert (folder / "n10.json").stat().st_mtime_ns == stamp
    assert same(again["rows"]) == same(out["rows"])
    assert "Cd order" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--cells-per-d", "16,x"], "expected a comma list of integers"),
    (["--cells-per-d", "2,4,8"], "do not resolve the bodies"),
    (["--t-end", "10", "--t-average", "20"], "longer than the run"),
])
def test_bad_options_are_refused(tmp_path, argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        convergence.main(argv + ["--run-dir", str(tmp_path / "conv")])
    assert err.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "conv").exists()
