import numpy as np
import pytest

from jaxflow.lilypad import read_bdim


def test_read_bdim_layout(tmp_path):
    nx, ny = 4, 2
    rows = []
    for i in range(nx + 2):  # x index slowest, one ghost layer
        for j in range(ny + 2):
            rows.append(f"{i + 0.1 * j}, {-(i + 0.1 * j)}, {10 * i + j}")
    path = tmp_path / "s.bdim"
    path.write_text("48.0\n0.18\n" + "\n".join(rows) + "\n")
    s = read_bdim(path, nx, ny, cells_per_d=24)
    assert (
        s.u.shape == (nx + 1, ny)
        and s.v.shape == (nx, ny + 1)
        and s.p.shape == (nx, ny)
    )
    # u[0] is the inflow face = Lily-Pad's first interior cell's left face (i = 1)
    assert float(s.u[0, 0]) == pytest.approx(1.1)
    assert float(s.v[0, ny]) == pytest.approx(-(1 + 0.1 * (ny + 1)))
    assert float(s.p[nx - 1, ny - 1]) == pytest.approx(10 * nx + ny)
    assert float(s.t) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="expected"):
        read_bdim(path, 5, 2, 24)


def test_reference_snapshot_if_present():
    import pathlib

    path = (
        pathlib.Path(__file__).resolve().parents[2]
        / "shared/reference/lilypad_init.bdim"
    )
    if not path.exists():
        pytest.skip("shared/reference not beside the checkout")
    s = read_bdim(path, 384, 192, 24)
    assert float(s.t) == pytest.approx(100.0, abs=0.05)
    np.testing.assert_allclose(np.asarray(s.u[0]), 1.0)  # uniform inflow
