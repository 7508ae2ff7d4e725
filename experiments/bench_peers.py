"""Our flow step beside the peers' standard incompressible steps.

    python -m experiments.benchmark peers --json runs/bench_peers.json
    python -m experiments.bench_peers --json runs/bench_peers.json    (the same)

Each peer runs in its own subprocess (``--peer NAME``), one after another, so that
they see the same machine and none inherits another's global switches (PhiFlow's JAX
backend turns float64 on at import). Every step is timed the same way: jitted, ``N``
steps inside one ``lax.scan``, one warm-up call (compilation) excluded, the median
(and the minimum) of ``--repeats`` calls, as ns per cell-step. PhiFlow's own
``jit_compile`` Python loop is timed as well (its host overhead per step).

Peers (the ``peers`` extra, installed in a separate venv: ``pip install -e .[peers]``):

* ``jax-cfd`` 0.2.1 (Kochkov et al. 2021, ``jax_cfd.base``):
  ``equations.semi_implicit_navier_stokes`` (explicit despite its name) with
  ``time_stepping.heun_rk2`` (two projections) or ``forward_euler`` (one), van Leer
  advection, ``pressure.solve_fast_diag``: periodic box (exact FFT solves) and a
  walled channel (periodic in x, no-slip walls in y, matmul fast diagonalisation).
  No bodies. The walled channel needs :func:`patch_jax_cfd_pad`.
* ``phiflow`` 3.4 (Holl et al.): its cylinder wake, an ``Obstacle(Sphere)``,
  semi-Lagrangian advection, explicit diffusion, an inflow mask, open boundaries and
  ``fluid.make_incompressible`` with a matrix-free CG pressure solve
  (:func:`phiflow_matrix_free`; its default sparse matrix overflows int32 at
  384 x 192).

A peer that is not installed is reported as skipped, one that fails as failed with
its reason; neither stops the run.
"""

from __future__ import annotations

from agents import runfolder
from experiments import cli
from experiments.bench import peers


def build_parser():
    return peers.add_arguments(
        cli.make_parser("python -m experiments.bench_peers", __doc__)
    )


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.errors(parser):
        if args.peer is not None:  # one peer, in this process (the driver's child)
            return peers.run_child(args)
        runfolder.check_output_file(args.json, "--json")
        peers.check(args)
        rows = peers.run(args)
        runfolder.write_output_json(args.json, rows)
    return rows


if __name__ == "__main__":
    main()
