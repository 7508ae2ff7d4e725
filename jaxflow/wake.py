"""The developed, uncontrolled wake: computed once, cached on disk, reused.

Fan et al. (2020) start control at t = 80 D/U of the uncontrolled flow started from
rest. The snapshot is keyed by a hash of the flow configuration, the start-up
perturbation, the end time and the scheme version, and stored as ``.npz`` (written to a
temporary file and renamed, so an interrupted run never leaves a broken cache entry).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pathlib
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.config import FlowConfig
from jaxflow.solver import (
    FlowState,
    Forces,
    check_finite,
    initial_state,
    make_rollout,
)

#: Bump when the numerics change, so stale snapshots are not reused.
SCHEME_VERSION = 2  # 2: first-moment immersion and incremental pressure (issue 9)
#: Start-up perturbation (see ``solver.initial_state``) used for the developed wake.
PERTURBATION = 0.1


def cache_dir() -> pathlib.Path:
    """``$JAXFLOW_CACHE``, or ``~/.cache/jaxflow``."""
    root = os.environ.get("JAXFLOW_CACHE") or pathlib.Path.home() / ".cache" / "jaxflow"
    return pathlib.Path(root)


def cache_key(config: FlowConfig, t_end: float) -> str:
    payload = json.dumps(
        {
            "config": config.to_dict(),
            "t_end": float(t_end),
            "perturbation": PERTURBATION,
            "scheme": SCHEME_VERSION,
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


@functools.lru_cache(maxsize=16)
def _jitted_rollout(config: FlowConfig, n: int):
    # Kept across calls, so chunked runs compile each chunk length once.
    return jax.jit(make_rollout(config, n))


def run_from_rest(
    config: FlowConfig,
    t_end: float,
    *,
    chunk: int = 250,
    rotation=None,
    progress: bool = True,
    state=None,
    record=None,
):
    """Integrate from ``state`` (default: rest) to ``t_end`` at a fixed rotation.

    Runs jitted chunks of ``chunk`` steps with a progress bar; raises ``SolverBlowUp``
    naming the step and time if the flow goes non-finite. ``record(forces)`` is called
    with each chunk's forces (host arrays). Returns the final state.
    """
    from tqdm.auto import tqdm

    n_total = int(round(t_end / config.dt))
    if state is None:
        state = initial_state(config, PERTURBATION)
    n_done = int(state.n)
    if rotation is None:
        rotation = np.zeros(len(config.bodies))
    rotation = jnp.asarray(rotation, state.u.dtype)
    bar = tqdm(
        total=n_total,
        initial=n_done,
        disable=not progress,
        unit="step",
        desc=f"{config.name} Re={config.re:g}",
        leave=False,
    )
    try:
        while n_done < n_total:
            n = min(chunk, n_total - n_done)
            t0 = float(state.t)
            state, forces = _jitted_rollout(config, n)(state, rotation)
            forces = jax.device_get(forces)
            check_finite(forces, t0, config.dt, n_done)
            if record is not None:
                record(forces)
            n_done += n
            bar.update(n)
    finally:
        bar.close()
    return state


#: Steps of force history kept with a cached wake (for the first observation).
HISTORY = 400


def save_state(path, state: FlowState, meta: dict | None = None, history=None):
    """Write ``state`` (and optionally a ``Forces`` history) to ``path`` atomically."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    os.close(fd)
    arrays = {k: np.asarray(v) for k, v in state._asdict().items()}
    if history is not None:
        arrays["history_total"] = np.asarray(history.total)
        arrays["history_pressure"] = np.asarray(history.pressure)
    np.savez(tmp, meta=json.dumps(meta or {}), **arrays)
    os.replace(tmp, path)


def load_state(path):
    """``(state, history)`` from :func:`save_state` (``history`` None if not saved)."""
    with np.load(path) as data:
        fields = {k: data[k] for k in FlowState._fields}
        history = None
        if "history_total" in data:
            history = Forces(data["history_total"], data["history_pressure"])
    return FlowState(**{k: jnp.asarray(v) for k, v in fields.items()}), history


def developed_wake(
    config: FlowConfig,
    t_end: float = 80.0,
    *,
    progress: bool = True,
    directory=None,
    with_history: bool = False,
):
    """The uncontrolled flow at ``t_end``: from the cache, or computed and cached.

    With ``with_history`` returns ``(state, forces)``, the forces of the last
    ``HISTORY`` steps before ``t_end`` (arrays ``(HISTORY, n_bodies, 2)``).
    """
    directory = pathlib.Path(directory) if directory else cache_dir()
    path = directory / f"wake-{config.name}-{cache_key(config, t_end)}.npz"
    state = history = None
    if path.exists():
        state, history = load_state(path)
    if state is None or (with_history and history is None):
        kept = []

        def record(forces):
            kept.append(forces)
            n = sum(f.total.shape[0] for f in kept)
            while kept and n - kept[0].total.shape[0] >= HISTORY:
                n -= kept.pop(0).total.shape[0]

        state = run_from_rest(config, t_end, progress=progress, record=record)
        history = Forces(
            *(np.concatenate(parts)[-HISTORY:] for parts in zip(*kept, strict=True))
        )
        save_state(path, state, {"config": config.to_dict(), "t_end": t_end}, history)
    return (state, history) if with_history else state
