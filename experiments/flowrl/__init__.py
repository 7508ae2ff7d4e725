"""The seed-vmapped TD3 run on a simulated flow (Fan et al., arXiv 2003.03419, §2.3 and
§3.3): the library behind ``experiments.drag_reduction``, ``experiments.power_gain``
and ``experiments.kalman_ablation``.

* ``settings``: :class:`Settings`, the frozen description of a run, and what its
  manifest records of them;
* ``experiment``: :class:`Experiment`, the environment, agent and trainer a
  :class:`Settings` describes;
* ``records``: the per-episode metrics, ``metrics.csv``, the traces and the summary;
* ``reference``: the static reference points (a sweep's, or two static runs);
* ``progress``: the progress bar;
* ``figures``: the learning curve, the time traces and the vorticity snapshots;
* ``training``: :func:`run`, one run folder from settings to summary, resumable.
"""
