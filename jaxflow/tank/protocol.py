"""The tank link's protocols, written once for both servers and both clients.

``../shared/TANK_PROTOCOL.md`` fixes two XML-RPC links (Fan et al. 2020, §2): protocol
T, where the tank (or ``jaxflow.tank.emulator``) serves and the trainer's environment
(``jaxflow.tank.env``) calls, and protocol A, where the agent (``agents.serve``) serves
and the lab's client (``jaxflow.tank.lab``, or the lab's own program) calls. This
module holds what both ends of either link must agree on: the fault codes, the fields
of ``tank.info`` and the facts of the rig (:class:`TankFacts`), and the checks of the
payloads.
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Real

#: Fault codes (XML-RPC ``faultCode``) of the tank link.
BAD_ARGUMENT = 1  # a malformed, out-of-range or non-finite argument
WRONG_STATE = 2  # a call in the wrong state (names the state)
ABORTED = 3  # the tow was aborted (watchdog, emergency stop)
INTERNAL = 4  # the server failed; the message says how
#: Protocol T: the fields of ``tank.info``'s struct (TANK_PROTOCOL.md); all but
#: ``protocol`` (the string "T1") are doubles.
TANK_INFO_FIELDS = (
    "protocol",
    "control_hz",
    "daq_hz",
    "eps_max",
    "rho",
    "U",
    "D",
    "L",
    "d",
    "still_s",
    "tow_s",
)


def is_real(x) -> bool:
    # bool is an int to Python but never a measurement or a command here.
    return isinstance(x, Real) and not isinstance(x, bool)


@dataclasses.dataclass(frozen=True)
class TankFacts:
    """Static facts of the rig (Fan et al. 2020, §2 and Appendix); ``info()`` is what
    protocol T's ``tank.info`` returns (``shared/TANK_PROTOCOL.md``).

    Units are SI: Hz, m/s, m, kg/m^3, s. ``tow_s`` is the whole tow, the still part
    included; ``reset_s`` is the pause while the carriage returns (not one of
    ``tank.info``'s required fields; sent as an extra one).
    """

    protocol: str = "T1"
    control_hz: float = 10.0
    daq_hz: float = 1000.0
    eps_max: float = 3.66
    rho: float = 1000.0
    U: float = 0.2
    D: float = 0.0508
    L: float = 9 * 0.0508
    d: float = 0.0508 / 8
    still_s: float = 4.0
    tow_s: float = 40.0
    reset_s: float = 120.0

    def __post_init__(self):
        if self.protocol != "T1":
            raise ValueError(f"TankFacts.protocol must be 'T1', got {self.protocol!r}")
        # Every number of tank.info but still_s, which may be 0 (checked below).
        for name in (f for f in TANK_INFO_FIELDS[1:] if f != "still_s"):
            value = getattr(self, name)
            if not (is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"TankFacts.{name} must be a finite number > 0, got {value!r}"
                )
        # Zero is a meaningful still part or return pause (tests, dry runs).
        for name in ("still_s", "reset_s"):
            value = getattr(self, name)
            if not (is_real(value) and math.isfinite(value) and value >= 0):
                raise ValueError(
                    f"TankFacts.{name} must be a finite number >= 0, got {value!r}"
                )
        if not self.still_s < self.tow_s:
            raise ValueError(
                f"TankFacts.still_s ({self.still_s!r}) must be below tow_s "
                f"({self.tow_s!r}): the tow needs a live part"
            )
        ratio = self.daq_hz / self.control_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"TankFacts.daq_hz ({self.daq_hz!r}) must be a whole multiple of "
                f"control_hz ({self.control_hz!r}): each control interval averages a "
                "whole number of DAQ samples"
            )
        if not self.d < self.D:
            raise ValueError(
                f"TankFacts.d ({self.d!r}) must be smaller than D ({self.D!r})"
            )

    # -- derived counts -------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control interval, s."""
        return 1.0 / self.control_hz

    @property
    def n_daq(self) -> int:
        """DAQ samples per control interval (100 in the paper)."""
        return round(self.daq_hz / self.control_hz)

    @property
    def n_still(self) -> int:
        """Control intervals of the still part: the first live one starts at
        t >= still_s (40 in the paper)."""
        return math.ceil(self.still_s * self.control_hz - 1e-9)

    @property
    def n_intervals(self) -> int:
        """Control intervals of the whole tow: done once t >= tow_s (400)."""
        return math.ceil(self.tow_s * self.control_hz - 1e-9)

    @property
    def n_live(self) -> int:
        """Live control intervals per tow (360 in the paper: "about 360 actions")."""
        return self.n_intervals - self.n_still

    @property
    def force_scale(self) -> float:
        """0.5 rho U^2 D L, N: the force of coefficient 1 (Fan et al. 2020, eq. 1)."""
        return 0.5 * self.rho * self.U**2 * self.D * self.L

    @property
    def shedding_hz(self) -> float:
        """Vortex-shedding frequency St U / D with St = 0.2 (0.787 Hz)."""
        return 0.2 * self.U / self.D

    def info(self) -> dict:
        """``tank.info``'s struct: plain Python str and float only (XML-RPC marshals
        neither numpy types nor ints above 2^31)."""
        names = (*TANK_INFO_FIELDS[1:], "reset_s")  # reset_s: an extra field
        out = {"protocol": str(self.protocol)}
        out.update({name: float(getattr(self, name)) for name in names})
        return out

    def replace(self, **changes) -> TankFacts:
        return dataclasses.replace(self, **changes)
