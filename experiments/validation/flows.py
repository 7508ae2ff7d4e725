"""The flow a measuring command builds from its options: a preset with the typed
changes, its ``max_rotation`` raised to the largest rate asked for, and without
``--dt`` the default time step (``experiments.cli.default_dt``)."""

from __future__ import annotations

from experiments import cli
from jaxflow.config import PRESETS


def flow_config(preset: str, cells_per_d: int, changes: dict, max_rotation=0.0):
    """The preset's flow with the typed changes; ``max_rotation`` raised to the
    largest rate asked for; without ``--dt``, :func:`experiments.cli.default_dt`. Bad
    values: one :class:`SettingsError` line."""
    make = PRESETS[preset]
    probe = cli.build_flow(make, {**changes, "cells_per_d": cells_per_d, "dt": 1e-6})
    rotation = max(probe.max_rotation, float(max_rotation))
    return cli.build_flow(
        make, {**changes, "cells_per_d": cells_per_d, "max_rotation": rotation}
    )
