"""The shared figure helpers: the backend they pick, and a vorticity picture."""

import os
import subprocess
import sys

from flows import tiny_three

from experiments.plots import plot_vorticity
from jaxflow.solver import initial_state

# Each case in a fresh interpreter: the backend is process-wide state.
PROBE = """
import matplotlib
{before}
from experiments.plots import pyplot
plt = pyplot()
print(matplotlib.get_backend().lower())
"""


def backend_after(before: str) -> str:
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(before=before)],
        capture_output=True,
        text=True,
        check=True,
        env=dict(os.environ, MPLBACKEND="svg"),
    )
    return out.stdout.strip().splitlines()[-1]


def test_pyplot_is_agg_unless_the_caller_chose_a_backend_first():
    # MPLBACKEND=svg stands for a notebook kernel's inline backend
    assert backend_after("") == "agg"
    assert backend_after("import matplotlib.pyplot") == "svg"


def test_plot_vorticity_writes_a_picture(tmp_path):
    cfg = tiny_three()
    path = plot_vorticity(initial_state(cfg, 0.1), cfg, tmp_path / "w" / "v.png")
    assert path.is_file() and path.read_bytes()[:4] == b"\x89PNG"
