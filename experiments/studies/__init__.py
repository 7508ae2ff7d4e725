"""The simulated study of Fan et al. (arXiv 2003.03419) regenerated from run folders,
the library of ``python -m experiments.reproduce`` (whose ``STUDIES`` names them in
their order): each study is one or more runs of the project's own commands, and the
markdown of its tables for RESULTS.md.

* :mod:`~experiments.studies.common`: a study and its parts (``Study``, ``Part``), the
  sizes (``Size``, ``PAPER``, ``SMALL``, ``size``), the tables' markdown (``table``,
  ``cell``, ``mean_std``, ``per_episode``), a part's ``summary``, ``sweep_of`` (the
  ``--reference`` to the study's sweep), the block markers (``BLOCK``, ``framed``,
  ``read_blocks``, ``replace_blocks``);
* :mod:`~experiments.studies.folders`: the committed study (``COMMITTED``), a run
  folder's ``folder_status``, the first ``finished_run`` of several (what the
  notebooks read);
* one module per study, each with ``parts(small, folder)`` and ``tables(folder,
  parts)``: :mod:`~experiments.studies.sweep` (``sweep-paper``,
  ``sweep-published_code``) and :mod:`~experiments.studies.mainjob` (``main-paper``,
  ``main-published_code``), each with ``study(preset)``;
  :mod:`~experiments.studies.power` (``power-paper``),
  :mod:`~experiments.studies.pendulum`, :mod:`~experiments.studies.tank`
  (``tank-emulator``), :mod:`~experiments.studies.gradient_static`,
  :mod:`~experiments.studies.gradient_policy` (with ``CORNER``, its finer sweep) and
  :mod:`~experiments.studies.ablation`, each with its ``STUDY``;
* :mod:`~experiments.studies.runner`: the settings (``ReproduceSettings``), the run
  of the studies' parts (``run``, ``run_part``, the tank ``emulator``, the
  ``machine``), the blocks (``block``, ``generated``, ``write_generated``), the merge
  into RESULTS.md (``write_into``) and ``tables_from``.
"""
