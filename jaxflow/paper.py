"""The numbers of Fan, Yang, Triantafyllou & Karniadakis (2020), written once.

*Reinforcement Learning for Active Flow Control in Experiments* (arXiv 2003.03419):
Table 1 and §2.2 (the simulation), the TD3 settings of §2.3, the towing tank of §2.1
and §3, and the values their published Lily-Pad client used where it differs from the
text. Every default in the project that stands for one of these reads it from here, as
gymnax's ``EnvParams`` carry a task's constants as their defaults; the test of this
module checks that no other library line writes them again.

Units: D (main cylinder diameter), U (free stream), D/U. This module imports nothing,
so a command's ``--help`` can show the defaults without loading JAX.
"""

from __future__ import annotations

import math

# -- Table 1 and §2.2: the simulated flow ------------------------------------------
#: Reynolds number U D / nu.
RE = 500.0
#: Grid cells per main-cylinder diameter (384 x 192 over the domain below).
CELLS_PER_D = 24
#: Domain length and height, in D; the main cylinder is 4 D behind the inlet and
#: centred across the height.
LENGTH = 16.0
HEIGHT = 8.0
INLET_TO_CENTRE = 4.0
#: Solver time step, D/U.
DT = 0.0075
#: Solver steps per action; the observation averages the forces over them.
STEPS_PER_ACTION = 16
#: The control interval, D/U: one action every ``STEPS_PER_ACTION * DT``.
ACTION_DT = STEPS_PER_ACTION * DT
#: Largest rotation rate eps = omega d / 2U of a control cylinder; an action
#: ``a in [-1, 1]`` sets ``eps = a EPS_MAX``.
EPS_MAX = 5.0
#: The episode: actions from the developed wake at ``T_START`` to ``T_END``, D/U.
T_START = 80.0
T_END = 130.0
#: The late window whose averages the studies report: ``t >= T_START + T_SETTLE``.
T_SETTLE = 5.0
#: Control-cylinder diameter d/D and the surface gap g/D to the main cylinder; the
#: control cylinders sit 60 degrees above and below the rear axis (2 pi / 3 from the
#: front stagnation point).
D_RATIO = 0.125
GAP = 0.025
CONTROL_ANGLE_DEG = 60.0
#: The published Lily-Pad client's gap (centre distance 0.7625 D).
GAP_PUBLISHED = 0.2
#: The weight of Cl^2 in the drag reward of cases I and II (Fan et al. §3.2.1).
CL_WEIGHT = 0.1

# -- TD3 (Fan et al., §2.3) --------------------------------------------------------
HIDDEN = (256, 256)
LEARNING_RATE = 1e-4
BATCH_SIZE = 512
GAMMA = 0.99
TAU = 0.005
TARGET_NOISE = 0.2
NOISE_CLIP = 0.5
POLICY_DELAY = 2
BUFFER_CAPACITY = 1_000_000
UPDATES_PER_EPISODE = 1000
#: Exploration noise std on the unit-box action: the drag task, the power task.
EXPLORE_STD = 0.1
EXPLORE_STD_POWER = 0.01

# -- the Kalman filter of the tank (cases I and III) -------------------------------
#: Scalar random walk per channel: process and sensor variances, initial estimate
#: and variance, reset per episode (the published agent server's values).
KALMAN_Q = 0.25
KALMAN_R = 11.0
KALMAN_X0 = 0.0
KALMAN_P0 = 1.0

# -- the towing tank (§2.1; its static map, §3.1; §3.2) ----------------------------
#: Reynolds number of the main cylinder in the tank, and that of the control
#: cylinders, Re_d = Re_D d / D.
TANK_RE = 10_160.0
TANK_RE_SMALL = TANK_RE * D_RATIO
#: The tank rig's largest rotation rate.
TANK_EPS_MAX = 3.66
#: Skin friction in the spin power, 0.027 / Re_d^(1/7) at the tank's Re_d, as the
#: paper rounds it.
TANK_C_F = 0.0097
#: Mean drag of the uncontrolled tank flow and the best static point's (eps2 = -eps1
#: = eps_max, Cl about 0).
TANK_CD0 = 1.171
TANK_CD_STAR = 0.72


def skin_friction_coefficient(re_small: float) -> float:
    """``C_f = 0.027 / Re_d^(1/7)``, the turbulent flat-plate skin friction that Fan
    et al. (2020, the equation for eta) use for the control cylinders' spin power, at
    the control cylinders' Reynolds number ``Re_d = Re_D d / D``.

    At the tank's Re_d (1270) it is 0.0097 as the paper rounds it (``TANK_C_F``); at
    the simulation's Re_D 500 (Re_d 62.5) it is 0.0150.
    """
    re_small = float(re_small)
    if not (math.isfinite(re_small) and re_small > 0):
        raise ValueError(f"Re_d must be positive and finite, got {re_small!r}")
    return 0.027 / re_small ** (1.0 / 7.0)
