"""The agent side of the towing tank: protocol A's agent (Fan et al., arXiv
2003.03419, Sec. 4), served over XML-RPC by ``python -m agents.serve``.

* :mod:`~agents.tank.agent`: :class:`~agents.tank.agent.TankAgent`, the agent as
  typed methods, holding the pieces below;
* :mod:`~agents.tank.config`: :class:`~agents.tank.config.ServeConfig`, its settings;
* :mod:`~agents.tank.refusal`: :class:`~agents.tank.refusal.Refused`, what it
  refuses;
* :mod:`~agents.tank.state`, :mod:`~agents.tank.episode`: its state and the
  episode's record;
* :mod:`~agents.tank.ownership`: one client per episode;
* :mod:`~agents.tank.actions`: the action path (filter, actor, record);
* :mod:`~agents.tank.programs`: the compiled pieces;
* :mod:`~agents.tank.training`: the background training;
* :mod:`~agents.tank.store`, :mod:`~agents.tank.files`: the checkpoints, records and
  metrics in the run folder.

The XML-RPC surface and the command line stay ``agents.serve``, the command that
the documents name.
"""
