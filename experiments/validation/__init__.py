"""The validation studies: the libraries under ``python -m experiments.simulate``,
``static_sweep``, ``grid_study``, ``convergence``, ``force_split``,
``momentum_balance`` and ``lilypad_compare``.

- ``simulation``: one flow at fixed rotation rates (``SimulateSettings``,
  ``build_settings``, ``check_window``, ``check_steps``, ``check``, ``run``).
- ``sweep``: the static sweep of Fan et al. (2020) Fig. 2 (``SweepSettings``,
  ``grid_points``, ``flow_bytes``, ``build_settings``, ``default_dir``, ``FREE``,
  ``run``); the points themselves are measured by ``jaxflow.static``.
- ``sweep_table``: the sweep's ``table.csv`` (``TABLE``, ``COLUMNS``, ``columns``,
  ``point_key``, ``read_table``, ``read_table_checked``, ``append_rows``).
- ``static_map``: what a sweep's table says (``summarise``: Cd0, Cd*, the eta curve)
  and its figure (``plot``).
- ``grid``: the paper flow on the anti-diagonal by resolution and band width
  (``GridStudySettings``, ``time_step``, ``measure``, ``convergence``,
  ``build_settings``, ``default_dir``, ``run``).
- ``convergence``: the single cylinder by resolution, orders and Richardson's
  estimates (``ConvergenceSettings``, ``time_step``, ``table``, ``build_settings``,
  ``default_dir``, ``run``).
- ``force_split``: the main cylinder's force beside a sub-cell gap under both splits
  (``plan``, ``measure``).
- ``flows``: the flow a measuring command builds from its options (``flow_config``).
- ``momentum``: the control-volume momentum balance around the bodies (``check``,
  ``measure``, ``format_table``).
- ``lilypad``: our wake against Lily-Pad's restart snapshot (``check_snapshot``,
  ``check``, ``run_and_measure``, ``measure``).
"""
