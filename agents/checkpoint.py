"""Atomic checkpoints of any pytree (agent state, buffer, keys, counters).

Fan et al. (arXiv 2003.03419, Sec. 3) train the tank agent over many tows with
two-minute resets in between, so a run must survive a stop: after every episode
the whole training state is written to one file in a run folder, and resuming
from it reproduces bit for bit the run that never stopped.

Format: ``flax.serialization`` msgpack of the state dict of the pytree (raw array
bytes, so floats round-trip exactly; no pickle of live objects). Typed PRNG keys
are stored as their ``key_data``. Writes go to a temporary file in the same folder,
are flushed to disk, then ``os.replace``d onto the final name, which is atomic on
POSIX: a reader sees the old checkpoint or the new one, never half of one.
"""

import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxflow import files

FILENAME = "checkpoint.msgpack"
METADATA = "checkpoint.json"


def _is_typed_key(x: Any) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def save(directory: str | os.PathLike, tree: Any, metadata: dict | None = None) -> Path:
    """Write ``tree`` to ``directory/checkpoint.msgpack`` atomically; return the path.

    ``metadata`` (JSON-serialisable: episode number, config) is written beside it
    in ``checkpoint.json`` for people; ``restore`` needs only the msgpack file.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    host = _encode(tree)
    path = directory / FILENAME
    files.atomic_write(path, serialization.to_bytes(host))
    if metadata is not None:
        text = json.dumps(metadata, indent=2, sort_keys=True, default=str)
        files.atomic_write(directory / METADATA, text.encode())
    return path


def _encode(tree: Any) -> Any:
    """Host numpy copies of every leaf; typed keys become their raw key data."""
    return jax.tree.map(
        lambda x: np.asarray(jax.random.key_data(x) if _is_typed_key(x) else x), tree
    )


def exists(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a checkpoint."""
    return (Path(directory) / FILENAME).is_file()


def restore(directory: str | os.PathLike, template: Any) -> Any:
    """Read the checkpoint in ``directory`` into the structure of ``template``.

    ``template`` is any pytree of the saved structure (e.g. a freshly initialised
    state); only its structure, dtypes and key implementations are used. Leaves come
    back as JAX arrays with the template's dtypes, bit-identical to what was saved.
    A template leaf spread over the devices of several processes (``jax.distributed``:
    every process reads the whole file) comes back spread the same way, each process
    placing its own slices.
    """
    path = Path(directory) / FILENAME
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    encoded = _encode(
        jax.tree.map(lambda x: np.empty(0) if _spans_processes(x) else x, template)
    )
    try:
        raw = serialization.from_bytes(encoded, path.read_bytes())
    except (ValueError, KeyError) as err:
        raise ValueError(
            f"checkpoint {path} does not match the template: {err}"
        ) from err

    def decode(saved, like):
        if _spans_processes(like):
            return _global_leaf(np.asarray(saved), like)
        if _is_typed_key(like):
            return jax.random.wrap_key_data(
                jnp.asarray(saved), impl=jax.random.key_impl(like)
            )
        saved = np.asarray(saved)
        if isinstance(like, bool | int | float):  # a Python counter stays one
            return type(like)(saved.item())
        like = np.asarray(like)
        if saved.shape != like.shape or saved.dtype != like.dtype:
            raise ValueError(
                f"checkpoint leaf {saved.shape}/{saved.dtype} does not match the "
                f"template's {like.shape}/{like.dtype}"
            )
        return jnp.asarray(saved)

    return jax.tree.map(decode, raw, template)


def _spans_processes(x: Any) -> bool:
    return isinstance(x, jax.Array) and not x.is_fully_addressable


def _global_leaf(saved: np.ndarray, like: jax.Array) -> jax.Array:
    """The saved whole value as an array placed like ``like`` (which spans several
    processes): this process fills the slices on its own devices."""
    typed = _is_typed_key(like)  # saved as its key data: trailing key dimensions
    shape = saved.shape[: like.ndim] if typed else saved.shape
    if shape != like.shape or (not typed and saved.dtype != like.dtype):
        raise ValueError(
            f"checkpoint leaf {saved.shape}/{saved.dtype} does not match the "
            f"template's {like.shape}/{like.dtype}"
        )
    out = jax.make_array_from_callback(saved.shape, like.sharding, lambda i: saved[i])
    if typed:
        return jax.random.wrap_key_data(out, impl=jax.random.key_impl(like))
    return out


def read_metadata(directory: str | os.PathLike) -> dict:
    """The JSON metadata written beside the checkpoint (empty if none)."""
    path = Path(directory) / METADATA
    return json.loads(path.read_text()) if path.is_file() else {}
