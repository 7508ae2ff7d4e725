"""``python -m experiments.simulate``: per-body forces and the bodies' total."""

import json

import numpy as np

from experiments import simulate


def test_simulate_reports_every_body_and_their_sum(tmp_path, capsys):
    out = tmp_path / "flow.json"
    simulate.main(["--preset", "published_code", "--cells-per-d", "8", "--domain",
                   "8x4", "--t-end", "1.5", "--t-average", "1.0", "--eps1", "-2",
                   "--eps2", "2", "--no-progress", "--json", str(out)])
    result = json.loads(out.read_text())
    printed = capsys.readouterr().out
    for force in ("total", "pressure"):
        bodies = result["bodies"][force]
        assert list(bodies) == ["main", "control1", "control2", "all"]
        for q in ("cd_mean", "cl_mean"):
            parts = sum(bodies[b][q] for b in ("main", "control1", "control2"))
            np.testing.assert_allclose(bodies["all"][q], parts, rtol=1e-5, atol=1e-6)
        # Spinning in opposite senses, the control cylinders feel opposite lifts
        # (Magnus) that the sum does not hide.
        assert bodies["control1"]["cl_mean"] * bodies["control2"]["cl_mean"] < 0
    assert "       all " in printed
