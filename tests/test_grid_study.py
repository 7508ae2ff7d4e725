"""`python -m experiments.grid_study` on a coarse grid: the table, its sums, resume."""

import json

import numpy as np
import pytest

from experiments import grid_study


def test_grid_study_writes_resumes_and_refuses(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JAXFLOW_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "grid"
    args = ["--preset", "paper", "--cells", "8", "--eps", "0,5",
            "--t-start", "2", "--t-settle", "0.5", "--t-average", "1", "--out",
            str(out)]
    table = grid_study.main(args)
    rows = table["rows"]
    assert [(r["cells_per_d"], r["eps"]) for r in rows] == [(8, 0.0), (8, 5.0)]
    for r in rows:
        parts = sum(r["cd"][b] for b in ("main", "control1", "control2"))
        np.testing.assert_allclose(r["cd"]["all"], parts, rtol=1e-5, atol=1e-6)
        assert r["dt"] == pytest.approx(0.0075 * 3)  # scaled with the cell
    # Spinning the control cylinders at eps_max cuts the main cylinder's drag.
    assert rows[1]["cd"]["main"] < rows[0]["cd"]["main"]
    capsys.readouterr()
    again = grid_study.main(args)  # every point is there: nothing is rerun
    assert capsys.readouterr().out == ""
    assert again["rows"] == json.loads((out / "grid_study.json").read_text())["rows"]
    with pytest.raises(SystemExit) as err:
        grid_study.main([*args[:4], "--eps", "x", "--out", str(out)])
    assert err.value.code == 2
