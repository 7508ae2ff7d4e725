import re
import warnings

import numpy as np
import pytest
from flows import tiny_three

from jaxflow import files, wake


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


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A tiny developed wake computed once: ``(cache file, state, history)``."""
    directory = tmp_path_factory.mktemp("clean")
    state, history = wake.developed_wake(
        tiny(), 0.5, progress=False, directory=directory, with_history=True
    )
    (path,) = directory.glob("wake-tiny-*.npz")
    return path, state, history


def _never(*a, **k):
    raise AssertionError("computed a wake")


def _assert_same_wake(got, want):
    (state, history), (state0, history0) = got, want
    for name in wake.FlowState._fields:
        np.testing.assert_array_equal(
            np.asarray(getattr(state, name)), np.asarray(getattr(state0, name))
        )
    np.testing.assert_array_equal(np.asarray(history.total), history0.total)
    np.testing.assert_array_equal(np.asarray(history.pressure), history0.pressure)


def _recompute_warned(directory, bad):
    """``developed_wake`` on a damaged cache: its result and the one warning's text."""
    with pytest.warns(wake.CacheWarning) as caught:
        got = wake.developed_wake(
            tiny(), 0.5, progress=False, directory=directory, with_history=True
        )
    messages = [str(w.message) for w in caught if w.category is wake.CacheWarning]
    assert len(messages) == 1, messages
    (message,) = messages
    assert str(bad) in message and "recomputing" in message and "\n" not in message
    return got, message


def _loads_cleanly(directory, path, monkeypatch, want):
    """The cache file at ``path`` now loads without a warning or any computing."""
    wake.load_state(path)
    monkeypatch.setattr(wake, "run_from_rest", _never)
    with warnings.catch_warnings():
        warnings.simplefilter("error", wake.CacheWarning)
        got = wake.developed_wake(
            tiny(), 0.5, progress=False, directory=directory, with_history=True
        )
    _assert_same_wake(got, want)
    assert not list(directory.glob("*.tmp*"))


def test_truncated_cache_file_is_recomputed_and_replaced(clean, tmp_path, monkeypatch):
    good, state, history = clean
    bad = tmp_path / good.name
    data = good.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    got, message = _recompute_warned(tmp_path, bad)
    assert "unreadable" in message and "zip" in message
    _assert_same_wake(got, (state, history))
    _loads_cleanly(tmp_path, bad, monkeypatch, (state, history))


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda s: s._replace(u=s.u[:, :-1]), "field u has shape"),
        (lambda s: s._replace(p=s.p.at[3, 4].set(np.nan)), "field p is not finite"),
        (lambda s: s._replace(n=s.n + 1), "step count"),
        ("missing p", "missing field"),
        ("garbage", "unreadable"),
    ],
    ids=["wrong-shape", "non-finite", "wrong-step", "missing-field", "not-npz"],
)
def test_damaged_cache_file_is_recomputed(clean, tmp_path, monkeypatch, damage, reason):
    good, state, history = clean
    bad = tmp_path / good.name
    if damage == "missing p":
        fields = {k: np.asarray(v) for k, v in state._asdict().items() if k != "p"}
        np.savez(bad, **fields)
    elif damage == "garbage":
        bad.write_bytes(b"not a zip file at all")
    else:
        wake.save_state(bad, damage(state), history=history)
    got, message = _recompute_warned(tmp_path, bad)
    assert reason in message
    _assert_same_wake(got, (state, history))
    _loads_cleanly(tmp_path, bad, monkeypatch, (state, history))


def test_check_cache_dir_rejects_a_regular_file(tmp_path):
    afile = tmp_path / "cache"
    afile.write_text("not a folder")
    with pytest.raises(wake.CacheError, match=re.escape(str(afile))) as err:
        wake.check_cache_dir(afile)
    assert isinstance(err.value, ValueError) and "\n" not in str(err.value)
    # a folder that would have to be made below the file names the file
    with pytest.raises(wake.CacheError, match=re.escape(f"below {afile}")):
        wake.check_cache_dir(afile / "sub")
    # a folder that does not exist yet is fine, and is not made
    fresh = tmp_path / "new" / "cache"
    assert wake.check_cache_dir(fresh) == fresh and not fresh.parent.exists()
    assert wake.check_cache_dir(str(tmp_path)) == tmp_path


def test_cache_env_pointing_at_a_file_fails_before_computing(tmp_path, monkeypatch):
    afile = tmp_path / "cache.txt"
    afile.write_text("not a folder")
    monkeypatch.setenv("JAXFLOW_CACHE", str(afile))
    monkeypatch.setattr(wake, "run_from_rest", _never)
    with pytest.raises(wake.CacheError, match=re.escape(str(afile))):
        wake.check_cache_dir()
    with pytest.raises(wake.CacheError, match=re.escape(str(afile))):
        wake.developed_wake(tiny(), 0.5, progress=False)


def test_check_cache_dir_rejects_an_unwritable_folder(tmp_path, monkeypatch):
    # as root, permission bits do not stop writes, so the check itself is stubbed
    monkeypatch.setattr(wake.os, "access", lambda path, mode: False)
    with pytest.raises(wake.CacheError, match=f"{re.escape(str(tmp_path))}.*writable"):
        wake.check_cache_dir(tmp_path)
    with pytest.raises(wake.CacheError, match=f"parent {re.escape(str(tmp_path))}"):
        wake.check_cache_dir(tmp_path / "missing")


def test_failed_save_leaves_no_temp_file(clean, tmp_path, monkeypatch):
    good, state, history = clean
    path = tmp_path / good.name
    path.write_bytes(good.read_bytes())

    def full_disk(fd):  # the temporary file is written, its flush to disk fails
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space"):
        wake.save_state(path, state, history=history)
    assert sorted(p.name for p in tmp_path.iterdir()) == [good.name]
    assert path.read_bytes() == good.read_bytes()
