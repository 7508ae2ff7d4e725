"""TD3 against a towing tank over protocol T (Fan et al., arXiv 2003.03419, §2.1 and
§3.2): the library behind ``experiments.tank_drag_reduction`` and
``experiments.tank_study``.

* ``settings``: :class:`TankSettings` (what a run computes), :class:`TankLink` (how
  it reaches the tank), the study's settings and the figures' reference points;
* ``options``: the commands' options, the token kept out of the run folder, the link;
* ``control``: the tows, the run folder (one seed after another), the study's four
  tasks, the summary and the figures;
* ``report``: what the commands print.
"""
