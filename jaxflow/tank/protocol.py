"""The tank link's protocols, written once for both servers and both clients.

``docs/tank_protocol.md`` describes two XML-RPC links (Fan et al. 2020, §2): protocol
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
import re
from decimal import Decimal
from numbers import Real
from pathlib import Path

import numpy as np

from jaxflow import paper

#: Fault codes (XML-RPC ``faultCode``) of the tank link.
BAD_ARGUMENT = 1  # a malformed, out-of-range or non-finite argument
WRONG_STATE = 2  # a call in the wrong state (names the state)
ABORTED = 3  # the tow was aborted (watchdog, emergency stop)
INTERNAL = 4  # the server failed; the message says how
#: Protocol T: the fields of ``tank.info``'s struct (docs/tank_protocol.md); all but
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
    protocol T's ``tank.info`` returns (``docs/tank_protocol.md``).

    Units are SI: Hz, m/s, m, kg/m^3, s. ``tow_s`` is the whole tow, the still part
    included; ``reset_s`` is the pause while the carriage returns (not one of
    ``tank.info``'s required fields; sent as an extra one).
    """

    protocol: str = "T1"
    control_hz: float = 10.0
    daq_hz: float = 1000.0
    eps_max: float = paper.TANK_EPS_MAX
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


# -- protocol T payloads --------------------------------------------------------------
# What protocol T's calls carry (``docs/tank_protocol.md``), checked here once: the
# tank (``jaxflow.tank.emulator``) checks what it is sent, the agent's environment
# (``jaxflow.tank.env``) what it is answered.

#: ``tank.step``'s struct: doubles ``t``, ``cd``, ``cl``; booleans ``live``, ``done``.
TANK_STEP_FIELDS = ("t", "cd", "cl", "live", "done")


class PayloadError(ValueError):
    """A payload of either protocol that breaks ``docs/tank_protocol.md``; the message
    names the field and what was wrong. A server answers it with a BAD_ARGUMENT
    fault; a client treats a malformed reply as its server's failure."""


def _shown(x) -> str:
    # A number is shown; anything else by its type (it may be long, or a secret).
    return (repr(x) if is_real(x) else type(x).__name__)[:40]


def _finite(x) -> bool:
    try:
        return is_real(x) and math.isfinite(x)
    except OverflowError:  # an XML-RPC <int> may have any number of digits
        return False


def split_lease(args, n: int) -> tuple[tuple, str | None]:
    """``(arguments, lease)`` of a call whose table lists ``n`` arguments: a client
    that received a lease from ``tank.start_episode`` sends it as an extra last
    argument (protocol T, "One client per tow"); ``lease`` is None for a call
    without one. Only a string in that extra place counts as a lease; anything else
    is left to the call's own arity check."""
    args = tuple(args)
    if len(args) == n + 1 and isinstance(args[-1], str):
        return args[:-1], args[-1]
    return args, None


def check_action(args) -> tuple[float, float]:
    """``tank.step``'s ``(a1, a2)`` (the lease split off) as floats: two finite
    numbers in [-1, 1], eps / eps_max (Fan et al. 2020, §2). A bool is refused:
    XML-RPC sends it as a boolean, never as a command."""
    if len(args) != 2:
        raise PayloadError(
            "takes two arguments (a1, a2), and the lease as a third where "
            f"tank.start_episode gave one; got {len(args)}"
        )
    for name, a in zip(("a1", "a2"), args, strict=True):
        if not (_finite(a) and -1 <= a <= 1):
            raise PayloadError(
                f"{name} must be a finite number in [-1, 1] (eps / eps_max), got "
                f"{_shown(a)}"
            )
    return float(args[0]), float(args[1])


def step_reply(t, cd, cl, live, done) -> dict:
    """``tank.step``'s struct in plain Python types (XML-RPC marshals no numpy)."""
    return {
        "t": float(t),
        "cd": float(cd),
        "cl": float(cl),
        "live": bool(live),
        "done": bool(done),
    }


def check_step_reply(reply) -> dict:
    """``tank.step``'s reply as the client needs it (:func:`step_reply`'s fields):
    ``t`` >= 0, ``cd`` and ``cl`` finite, ``live`` and ``done`` booleans; extra
    fields are the tank's own and are dropped. Raises PayloadError naming the
    field."""
    if not isinstance(reply, dict):
        raise PayloadError(f"tank.step's reply must be a struct, got {_shown(reply)}")
    missing = [name for name in TANK_STEP_FIELDS if name not in reply]
    if missing:
        raise PayloadError(f"tank.step's reply lacks {missing}")
    for name in ("t", "cd", "cl"):
        if not _finite(reply[name]):
            raise PayloadError(
                f"tank.step's reply: {name} must be a finite number, got "
                f"{_shown(reply[name])}"
            )
    if reply["t"] < 0:
        raise PayloadError(f"tank.step's reply: t must be >= 0, got {reply['t']!r}")
    for name in ("live", "done"):
        if not isinstance(reply[name], bool):
            raise PayloadError(
                f"tank.step's reply: {name} must be a boolean, got "
                f"{_shown(reply[name])}"
            )
    return step_reply(*(reply[name] for name in TANK_STEP_FIELDS))


def check_start_reply(reply) -> tuple[int, str | None]:
    """``(episode, lease)`` of ``tank.start_episode``'s struct: ``episode`` an int,
    ``lease`` a non-empty string, or None from a tank that leases no tows (a tank
    written to the table keeps working)."""
    if not isinstance(reply, dict):
        raise PayloadError(
            f"tank.start_episode's reply must be a struct, got {_shown(reply)}"
        )
    episode = reply.get("episode")
    if not isinstance(episode, int) or isinstance(episode, bool):
        raise PayloadError(
            f"tank.start_episode's reply: episode must be an int, got {_shown(episode)}"
        )
    lease = reply.get("lease")
    if lease is not None and not (isinstance(lease, str) and lease):
        raise PayloadError(
            "tank.start_episode's reply: lease must be a non-empty string, got "
            f"{_shown(lease) if not isinstance(lease, str) else 'an empty one'}"
        )
    return episode, lease


def check_info(info) -> dict:
    """``tank.info``'s struct checked against the table: every field of
    :data:`TANK_INFO_FIELDS`, ``protocol`` "T1", the numbers finite and > 0 (``still_s``
    >= 0, below ``tow_s``). Returns it as given (extra fields, e.g. ``reset_s``,
    kept). Raises PayloadError naming the field."""
    if not isinstance(info, dict):
        raise PayloadError(f"tank.info's reply must be a struct, got {_shown(info)}")
    missing = [name for name in TANK_INFO_FIELDS if name not in info]
    if missing:
        raise PayloadError(f"tank.info lacks {missing}")
    if info["protocol"] != "T1":
        raise PayloadError(
            f"tank.info: the tank speaks protocol {info['protocol']!r}, not T1"
        )
    for name in TANK_INFO_FIELDS[1:]:
        x, bound = info[name], (">= 0" if name == "still_s" else "> 0")
        if not (_finite(x) and (x >= 0 if name == "still_s" else x > 0)):
            raise PayloadError(
                f"tank.info: {name} must be a finite number {bound}, got {_shown(x)}"
            )
    if not info["still_s"] < info["tow_s"]:
        raise PayloadError(
            f"tank.info: still_s ({info['still_s']!r}) must be below tow_s "
            f"({info['tow_s']!r}): the tow needs a live part"
        )
    return info


# -- protocol A payloads --------------------------------------------------------------
# What protocol A's calls carry (``docs/tank_protocol.md``, "Encodings"), written once
# for both ends: the agent server (``agents.serve``) decodes the lab's states and
# voltages and encodes its actions here; the lab client (``jaxflow.tank.lab``, or a
# lab's own program written for the published server) encodes states and decodes
# actions through the same functions. A malformed payload is a :class:`PayloadError`:
# the agent answers it with a BAD_ARGUMENT fault, the lab stops the tow.


#: Largest |Cl|, |Cd| accepted from the lab: far beyond any physical value (Cd ~ 1),
#: small enough that squares stay finite in float32, so a glitch cannot poison the
#: agent's replay buffer.
MAX_COEFFICIENT = 1e4
#: Channels of the six-axis force/torque sensor (Fan et al. 2020, Appendix).
CHANNELS = 6
#: Newtons per pound-force (the ATI calibration gives lbf and lbf-inch).
NEWTONS_PER_LBF = 4.44822
#: A number of the string payloads: Java's ``Double.toString`` / ``Float.toString``
#: and Python's ``repr`` both fit; no "NaN", "Infinity", whitespace, underscores,
#: hexadecimal or non-ASCII digits (which Python's ``float`` would all take).
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def _short(payload, limit: int = 80) -> str:
    """A short ``repr`` of a payload for an error message."""
    text = repr(payload)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def java_double_str(x: float) -> str:
    """``x`` as Java's ``Double.toString`` prints it, as the published simulation
    client sends states: the shortest digits that round-trip, decimal notation for
    1e-3 <= |x| < 1e7 (``"0.123"``, ``"100.0"``), else ``"1.2E-4"``, ``"1.0E7"``."""
    x = float(x)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    sign = "-" if math.copysign(1.0, x) < 0 else ""
    if x == 0:
        return sign + "0.0"
    # repr gives the shortest round-tripping digits (as Java does since JDK 19).
    digits_t, exp = Decimal(repr(abs(x))).normalize().as_tuple()[1:]
    digits = "".join(map(str, digits_t))
    point = len(digits) + exp  # value = 0.DIGITS x 10^point
    if 1e-3 <= abs(x) < 1e7:
        if point <= 0:
            return f"{sign}0.{'0' * -point}{digits}"
        whole = digits[:point].ljust(point, "0")
        frac = digits[point:] or "0"
        return f"{sign}{whole}.{frac}"
    return f"{sign}{digits[0]}.{digits[1:] or '0'}E{point - 1}"


def check_coefficient(value: float, name: str, where: str) -> float:
    """``value`` if it is a finite coefficient of magnitude <= MAX_COEFFICIENT."""
    if not (math.isfinite(value) and abs(value) <= MAX_COEFFICIENT):
        raise PayloadError(
            f"{name} = {value!r} from {where} is not a finite coefficient of "
            f"magnitude <= {MAX_COEFFICIENT:g}"
        )
    return value


def format_state(cl: float, cd: float) -> str:
    """The string state ``"Cl_Cd"``, numbers as Java prints them (the published
    simulation client's encoding)."""
    return f"{java_double_str(cl)}_{java_double_str(cd)}"


def parse_state(payload) -> tuple[float, float]:
    """``"Cl_Cd"`` -> ``(cl, cd)``, strictly: two finite decimal numbers of magnitude
    <= MAX_COEFFICIENT, as Java's ``String.valueOf`` prints them (``1.2E-4``) or as
    any plain decimal; anything else (``NaN``, ``Infinity``, spaces, a third field)
    is a PayloadError naming the payload."""
    if not isinstance(payload, str):
        raise PayloadError(f"expected a 'Cl_Cd' string, got {_short(payload)}")
    parts = payload.split("_")
    if len(parts) != 2:
        raise PayloadError(
            f"expected a state 'Cl_Cd' of two numbers joined by '_', got "
            f"{_short(payload)} ({len(parts)} fields)"
        )
    values = []
    for name, part in zip(("Cl", "Cd"), parts, strict=True):
        if len(part) > 64 or not _NUMBER.fullmatch(part):
            raise PayloadError(
                f"{name} in the state {_short(payload)} is not a finite decimal "
                f"number: {_short(part)}"
            )
        where = f"the state {_short(payload)}"
        values.append(check_coefficient(float(part), name, where))
    return values[0], values[1]


def format_action(action) -> str:
    """The string action ``"a1_a2"``: exact decimals (``repr``) that Java's
    ``Double.parseDouble`` and :func:`parse_action` read back bit for bit."""
    return "_".join(repr(float(a)) for a in action)


def parse_action(reply, mode: str) -> tuple[float, float]:
    """The agent's action: ``"a1_a2"`` (``mode`` "string") or ``[a1, a2]``
    ("voltage"), checked: two finite numbers in [-1, 1] (eps / eps_max). Raises
    PayloadError naming what is wrong: the published client applied zero rotation on
    a bad reply, silently; a lab client of this project stops instead."""
    if mode == "string":
        if not isinstance(reply, str):
            raise PayloadError(f"expected a string 'a1_a2', got {type(reply).__name__}")
        parts = reply.split("_")
        if len(parts) != 2:
            raise PayloadError(f"expected 'a1_a2', got {reply[:80]!r}")
        if not all(len(p) <= 64 and _NUMBER.fullmatch(p) for p in parts):
            raise PayloadError(
                f"'a1_a2' must hold two decimal numbers, got {reply[:80]!r}"
            )
        values = [float(p) for p in parts]
    elif mode == "voltage":
        if not isinstance(reply, list | tuple) or len(reply) != 2:
            raise PayloadError(f"expected a list [a1, a2], got {str(reply)[:80]}")
        if not all(is_real(v) for v in reply):
            raise PayloadError(f"[a1, a2] must be numbers, got {reply!r:.80}")
        try:
            values = [float(v) for v in reply]
        except OverflowError:  # an XML-RPC <int> may have any number of digits
            raise PayloadError(f"[a1, a2] are out of range: {reply!r:.80}") from None
    else:
        raise ValueError(f"mode must be 'string' or 'voltage', got {mode!r}")
    for name, v in zip(("a1", "a2"), values, strict=True):
        if not (math.isfinite(v) and -1.0 <= v <= 1.0):
            raise PayloadError(f"{name} = {v!r} is not a finite number in [-1, 1]")
    return values[0], values[1]


def check_voltages(volts, what: str = "the voltage list") -> np.ndarray:
    """A flat, channel-major list of ``6 n`` raw voltages (six channels of n samples
    each) as a float64 array, checked. PayloadError naming the value: not a list (or
    a 1-d numeric array), a length that is not a positive multiple of 6, an element
    that is not a number (booleans included: XML-RPC sends them as booleans, never
    as measurements), one too large for a float, a non-finite one."""
    if isinstance(volts, np.ndarray):
        if volts.ndim != 1 or volts.dtype.kind not in "iuf":
            raise PayloadError(
                f"{what} must be a flat list of numbers, got an array of shape "
                f"{volts.shape} and dtype {volts.dtype}"
            )
        values = volts.astype(np.float64)
    elif isinstance(volts, list | tuple):
        n = len(volts)
        if not all(type(v) is float for v in volts):  # XML-RPC doubles: fast path
            for i, v in enumerate(volts):
                at = f"{what}: voltage {i} (channel {i // max(n // CHANNELS, 1)})"
                if not is_real(v):
                    raise PayloadError(
                        f"{at} is {_short(v, 40)} of type {type(v).__name__}, not "
                        "a number"
                    )
                # An XML-RPC <int> may have any number of digits; beyond 2^53 a
                # float no longer holds it exactly, and no sensor reads that.
                if isinstance(v, int) and abs(v) > 2**53:
                    raise PayloadError(
                        f"{at} = {_short(v, 40)} is out of range (too large)"
                    )
        values = np.asarray(volts, np.float64).reshape(-1)
    else:
        raise PayloadError(
            f"{what} must be a flat list of numbers, got {type(volts).__name__}"
        )
    n = len(values)
    if n == 0 or n % CHANNELS:
        raise PayloadError(
            f"{what} must hold 6 channels x n samples (a positive multiple of 6 "
            f"numbers, channel-major), got {n} values"
        )
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        i = int(bad[0])
        raise PayloadError(
            f"{what}: voltage {i} (channel {i // (n // CHANNELS)}) is "
            f"{values[i]!r}, not finite ({bad.size} non-finite value(s))"
        )
    return values


def channel_means(volts: np.ndarray) -> np.ndarray:
    """Per-channel means (6,) of a checked flat, channel-major voltage array."""
    with np.errstate(over="ignore", invalid="ignore"):  # checked by the caller
        return volts.reshape(CHANNELS, -1).mean(axis=1)


def check_calibration(calibration, where: str = "calibration") -> np.ndarray:
    """The sensor's calibration as a finite 6x6 float array, or ValueError."""
    try:
        cal = np.asarray(calibration, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where} must be a 6x6 matrix of numbers: {err}") from None
    if cal.shape != (CHANNELS, CHANNELS):
        raise ValueError(f"{where} must be a 6x6 matrix, got shape {cal.shape}")
    if not np.all(np.isfinite(cal)):
        raise ValueError(f"{where} has non-finite entries")
    return cal


def check_facts(facts) -> TankFacts:
    if not isinstance(facts, TankFacts):
        raise ValueError(f"facts must be a TankFacts, got {type(facts).__name__}")
    return facts


def volts_to_coefficients(
    volts,
    calibration: np.ndarray,
    facts: TankFacts,
    tare: np.ndarray | None = None,
) -> np.ndarray:
    """``(Cl, Cd)`` from one control interval of raw sensor volts, as the published
    server computes them (``docs/tank_protocol.md``, protocol A; Fan et al. 2020,
    eq. 1).

    ``volts`` is flat and channel-major (six channels of n samples): each channel is
    averaged, the 6x6 ``calibration`` maps the six means to loads in lbf and lbf-inch,
    whose rows 0 and 1 are (lift, drag); times 4.44822 N/lbf, divided by
    0.5 rho U^2 D L. ``tare`` is subtracted: either the carriage-at-rest coefficients
    ``(Cl, Cd)`` (shape (2,), e.g. this function applied to the tare volts), or the
    tare's raw volts themselves (a flat channel-major list of 6 m values, m >= 1;
    averaged per channel and subtracted before calibration, the same by linearity).

    Returns a (2,) float array ``(cl, cd)``; raises ValueError (a PayloadError for a
    malformed voltage list) naming what is wrong.
    """
    facts = check_facts(facts)
    cal = check_calibration(calibration)
    means = channel_means(check_voltages(volts, "volts"))
    offset = np.zeros(2)
    if isinstance(tare, np.ndarray) and tare.shape == (2,):
        if tare.dtype.kind not in "iuf" or not np.all(np.isfinite(tare)):
            raise ValueError("tare (Cl, Cd) must be two finite numbers")
        offset = tare.astype(float)
    elif tare is not None:
        # Anything else must be the tare's raw volts; a plain list of two is refused
        # (not guessed at) by the multiple-of-6 check, whose message says so.
        tare_volts = check_voltages(tare, "tare (raw volts, or a (2,) array)")
        with np.errstate(over="ignore", invalid="ignore"):
            means = means - channel_means(tare_volts)
    with np.errstate(over="ignore", invalid="ignore"):
        loads = cal @ means  # lbf and lbf-inch; rows 0, 1: lift, drag
        coeffs = loads[:2] * NEWTONS_PER_LBF / facts.force_scale - offset
    if not np.all(np.isfinite(coeffs)):
        # Finite but absurd volts can overflow; refuse rather than hand on inf.
        raise PayloadError("volts are too large: the coefficients overflow")
    return coeffs


def load_calibration(path) -> np.ndarray:
    """The sensor's 6x6 calibration matrix (volts -> lbf, lbf-inch) from a text file,
    the one file both ends of protocol A's voltage mode must share.

    ``#`` starts a comment; numbers are separated by commas or whitespace. Raises
    ValueError naming the file if it cannot be read, is not 6x6, has non-finite
    entries or is singular (condition number above 1e10).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read calibration file {str(path)!r}: {err}") from None
    # Comma- or whitespace-separated: make it whitespace, but keep comments intact
    # (a comma inside a comment must not matter).
    lines = [line.partition("#")[0].replace(",", " ") for line in text.splitlines()]
    if not any(line.strip() for line in lines):
        raise ValueError(
            f"calibration file {str(path)!r} holds no numbers; expected a 6x6 matrix"
        )
    try:
        cal = np.loadtxt(lines, dtype=float, ndmin=2)
    except ValueError as err:
        raise ValueError(
            f"calibration file {str(path)!r} is not a table of numbers: {err}"
        ) from None
    if cal.shape != (CHANNELS, CHANNELS):
        raise ValueError(
            f"calibration file {str(path)!r} must hold a 6x6 matrix, got shape "
            f"{cal.shape}"
        )
    if not np.all(np.isfinite(cal)):
        raise ValueError(f"calibration file {str(path)!r} has non-finite entries")
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(cal)
    if not (np.isfinite(cond) and cond < 1e10):
        raise ValueError(
            f"calibration file {str(path)!r} holds a singular (or nearly singular) "
            f"matrix: condition number {cond:.3g}"
        )
    return cal
