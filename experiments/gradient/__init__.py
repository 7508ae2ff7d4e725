"""Gradient control beside RL (Fan et al., arXiv 2003.03419): the static optimum and a
closed-loop policy found by the solver's gradient, the library of ``python -m
experiments.gradient_control static | policy | windows``.

* :mod:`~experiments.gradient.settings`: the runs' settings
  (:class:`~experiments.gradient.settings.StaticSettings`, ``PolicySettings``,
  ``WindowsSettings`` over ``FlowSettings``), built from the options by
  :func:`~experiments.gradient.settings.from_args`; the task's late window
  (``LATE``, ``late_start``, ``late_mask``);
* :mod:`~experiments.gradient.options`: each subcommand's arguments (``ADD``), its
  parser (``sub_parser``), the options a run from Python records (``options_for``),
  the default run folder;
* :mod:`~experiments.gradient.runs`: the run folders' commands (``COMMANDS``), the
  readers of their tables, the checks of a resume, ``open_run`` (from Python) and
  ``take_over`` (after ``cli.prepare``);
* :mod:`~experiments.gradient.sweep`: the static sweep of the same flow, its reading
  errors as one ``--reference`` line;
* :mod:`~experiments.gradient.td3`: the TD3 run folder compared with (``check_td3``,
  ``TD3Run``) and its episodes and wall time to 95 % (``td3_comparison``);
* :mod:`~experiments.gradient.figures`: ``gradient_static.png``,
  ``gradient_policy.png``, ``gradient_norms.png``;
* :mod:`~experiments.gradient.static`: the static descent by projected Adam
  (``run_static``, ``descend``);
* :mod:`~experiments.gradient.policy`: the policy by truncated BPTT against TD3
  (``run_policy``, ``train_policy``, ``summarise_policy``);
* :mod:`~experiments.gradient.windows`: the gradient's norm and agreement against
  the window length (``run_windows``, ``study_windows``).

Each of the last three has ``run_prepared(prep)``, its subcommand after
``cli.prepare``.
"""
