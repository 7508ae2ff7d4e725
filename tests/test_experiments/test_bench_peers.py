"""``python -m experiments.benchmark peers`` without the peers installed: the JSON
rows of ours on a tiny grid, and a missing peer reported as skipped (issue 19)."""

import json

import pytest

from experiments import benchmark
from experiments.bench import peers

ROW_KEYS = {"peer", "variant", "status", "ns_per_cell_step", "pressure_solves_per_step"}


@pytest.fixture
def without_peers(monkeypatch):
    """jax-cfd and PhiFlow missing, whatever this venv holds."""
    monkeypatch.setitem(peers.PEERS, "jax-cfd", "no_such_module_jax_cfd")
    monkeypatch.setitem(peers.PEERS, "phiflow", "no_such_module_phi")


def test_missing_peer_is_skipped(without_peers):
    assert "not installed" in peers.missing("jax-cfd")
    assert peers.missing("jaxflow") is None
    (r,) = peers.run_peer("phiflow", None)  # nothing is started
    assert r["status"] == "skipped" and "no_such_module_phi" in r["reason"]
    assert ROW_KEYS <= r.keys() and r["ns_per_cell_step"] is None


def test_tiny_run_writes_rows(without_peers, tmp_path, capsys):
    out = tmp_path / "peers.json"
    # ours in its own subprocess, as on the paper grid; 64 x 32, a few steps
    benchmark.main(
        ["peers", "--cells-per-d", "8", "--domain", "8x4", "--steps", "4"]
        + ["--repeats", "2", "--json", str(out)]
    )
    rows = json.loads(out.read_text())
    assert [r["peer"] for r in rows] == ["jaxflow", "jaxflow", "jax-cfd", "phiflow"]
    for r in rows:
        assert ROW_KEYS <= r.keys()
        assert r["peer"] in ("jaxflow", "jax-cfd", "phiflow")
    ours, lagged, cfd, phi = rows
    assert ours["status"] == lagged["status"] == "ok"
    assert (ours["peer"], ours["variant"]) == peers.BASELINE
    assert ours["grid"] == [64, 32] and ours["dtype"] == "float32"
    assert ours["pressure_solves_per_step"] == 2
    assert lagged["pressure_solves_per_step"] == 1
    assert ours["finite"] and ours["ns_per_cell_step"] > 0
    assert ours["ratio_to_ours"] == pytest.approx(1.0)
    expected = ours["ms_per_step"] * 1e6 / (64 * 32)
    assert ours["ns_per_cell_step"] == pytest.approx(expected)
    assert len(ours["ms_per_step_all"]) == 2 and ours["steps"] == 4
    assert cfd["status"] == phi["status"] == "skipped"
    assert cfd["ratio_to_ours"] is None
    printed = capsys.readouterr().out
    assert "jax-cfd" in printed and "skipped" in printed


def test_bad_options_are_refused_before_any_peer_runs(tmp_path, monkeypatch, capsys):
    def no_peer(*_):
        raise AssertionError("a peer ran")

    monkeypatch.setattr(peers, "run_peer", no_peer)
    for argv, message in (
        (["--json", str(tmp_path)], "is a directory"),
        (["--cells-per-d", "8", "--domain", "2x1"], "does not fit"),
    ):
        with pytest.raises(SystemExit) as exit_:
            benchmark.main(["peers", *argv])
        assert exit_.value.code == 2
        assert message in capsys.readouterr().err
