"""The towing tank's one home (Fan et al. 2020, §2; ``docs/tank_protocol.md``).

* :mod:`~jaxflow.tank.protocol`: fault codes, ``tank.info``'s facts, payload checks;
* :mod:`~jaxflow.tank.rpc`: the hardened XML-RPC plumbing of both links;
* :mod:`~jaxflow.tank.env`: the environment the trainer drives (protocol T client);
* :mod:`~jaxflow.tank.emulator`: the stand-in tank's wire methods (protocol T server),
  over :mod:`~jaxflow.tank.tow` (its state machine and lease),
  :mod:`~jaxflow.tank.pacing` (its clock), :mod:`~jaxflow.tank.watchdog` (the silence
  check) and :mod:`~jaxflow.tank.events` (its event log);
* :mod:`~jaxflow.tank.surrogate`, :mod:`~jaxflow.tank.cfd`: its physics backends;
* :mod:`~jaxflow.tank.calibration`: the sensor's voltages and coefficients;
* :mod:`~jaxflow.tank.lab`: the paper's lab client (protocol A client);
* ``python -m jaxflow.tank``: the emulator's server or the lab client.

The modules are imported on demand; only :mod:`~jaxflow.tank.env` and
:mod:`~jaxflow.tank.cfd` import JAX.
"""
