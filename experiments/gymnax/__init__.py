"""TD3 from ``agents/`` on gymnax 1.0's box-action environments (Pendulum-v1, ...),
many seeds in one ``jit(vmap)`` program, under the usual ``online`` protocol or the
``episodic`` one of Fan et al. (arXiv 2003.03419, Sec. 2.2): the library behind
``experiments.td3_gymnax``.

* ``settings``: :class:`GymnaxSettings`, the checked options of a run, the protocols'
  defaults (``PROTOCOLS``) and the environments with a box (``ENVS``);
* ``experiment``: the environment, the TD3 configs, the memory check and the trainer
  a run's settings describe (:func:`prepare_run`);
* ``options``: the command line (:func:`build_parser`) and the settings it makes;
* ``figures``: the learning curve;
* ``report``: what the command prints;
* ``training``: :func:`run`, one run folder from settings to summary, resumable, and
  :func:`run_command`, the same from a prepared command line.
"""
