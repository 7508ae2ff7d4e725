import numpy as np
import pytest
from flows import tiny_three

from jaxflow import wake


def tiny(**kw):
    return tiny_three(**kw)


def test_developed_wake_is_cached_and_reused(tmp_path, monkeypatch):
    cfg = tiny()
    state, history = wake.developed_wake(
        cfg, 0.5, progress=False, directory=tmp_path, with_history=True
    )
    assert int(state.n) == 50 and history.total.shape == (50, 3, 2)
    files = list(tmp_path.glob("wake-tiny-*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp*"))

    def fail(*a, **k):
        raise AssertionError("recomputed a cached wake")

    monkeypatch.setattr(wake, "run_from_rest", fail)
    again, hist2 = wake.developed_wake(
        cfg, 0.5, progress=False, directory=tmp_path, with_history=True
    )
    np.testing.assert_array_equal(np.asarray(again.u), np.asarray(state.u))
    np.testing.assert_array_equal(np.asarray(hist2.total), np.asarray(history.total))
    # another configuration is another key
    with pytest.raises(AssertionError, match="recomputed"):
        wake.developed_wake(tiny(re=120.0), 0.5, progress=False, directory=tmp_path)


def test_cache_key_depends_on_config_and_time():
    a = wake.cache_key(tiny(), 80.0)
    assert a == wake.cache_key(tiny(), 80.0)
    assert a != wake.cache_key(tiny(), 79.0)
    assert a != wake.cache_key(tiny(dt=0.005), 80.0)
