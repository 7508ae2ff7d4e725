"""The benchmarks behind ``python -m experiments.benchmark SUBCOMMAND`` (and
``experiments.bench_td3``, ``bench_tank``, ``bench_peers``). Each benchmark module
offers ``add_arguments(parser)``, ``check(args)`` (every refusal before anything is
computed) and ``run(args)`` (measure, print, return the numbers).

* ``common``: the machine a result ran on, ``best_time`` of a jitted call, the bare
  periodic rFFT Poisson solve the flow benchmarks divide by, the shared options.
* ``solver``: compile time and steps per second of the flow step, one flow and a
  vmapped batch of 4, against the bare solve.
* ``breakdown``: where the step's time goes (pressure solves, advection, bodies, the
  rest), the solve's pieces, the compiled step's kernels, repeatability.
* ``env``: one environment step against its 16 bare solver steps.
* ``td3``: 1000 TD3 updates at batch 512, their FLOP rate against a matmul chain,
  4 vmapped seeds, Stable-Baselines3's TD3 beside them.
* ``mainjob``: the main job (``python -m experiments.drag_reduction``) run as a
  command from a ``Settings``, its wall time and its ``metrics.csv``.
* ``train``: the main job's wall time, seeds x episodes and one seed, against the
  bare acting.
* ``tank``: the tank link's cost per control step (``io_callback``, protocol T,
  protocol A).
* ``peers``: our step beside jax-cfd's and PhiFlow's, one subprocess per peer.
* ``gpu``: ns per cell-step of vmapped flows and the main job's episode time on the
  first device, a reduced version on a CPU alone.
"""
