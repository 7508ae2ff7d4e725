"""Bodies as signed distances: circles, their smooth masks and rigid-body velocities.

As in WaterLily (Weymouth & Yue 2011), a body is its signed distance ``s`` (negative
inside); the immersion mask is a smoothed step of ``s`` with compact support
``|s| < width``; its gradient gives the surface normal used by the pressure force.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Circle:
    """A circle of diameter ``d`` centred at ``(x, y)``, all in units of D."""

    x: float
    y: float
    d: float
    name: str = ""

    def __post_init__(self):
        if not (self.d > 0 and np.isfinite(self.d)):
            raise ValueError(
                f"Circle {self.name!r}: diameter must be positive, got {self.d}"
            )
        if not (np.isfinite(self.x) and np.isfinite(self.y)):
            raise ValueError(f"Circle {self.name!r}: centre must be finite")

    @property
    def r(self) -> float:
        return 0.5 * self.d

    def signed_distance(self, x, y):
        return np.hypot(x - self.x, y - self.y) - self.r


#: Body treatments (``FlowConfig.immersion``): ``"bdim"``, boundary data immersion with
#: the kernel's first moment (Maertens & Weymouth 2015); ``"brinkman"``, the blend with
#: the mask alone (zeroth order, Weymouth & Yue 2011).
IMMERSIONS = ("bdim", "brinkman")


def smooth_step(s, width):
    """Solid fraction: 1 for ``s <= -width``, 0 for ``s >= width``, C1 in between.

    The kernel of Weymouth & Yue (2011), eq. 10: ``1/2 - s/(2w) - sin(pi s/w)/(2 pi)``.
    """
    s = np.clip(s / width, -1.0, 1.0)
    return 0.5 - 0.5 * s - np.sin(np.pi * s) / (2 * np.pi)


def first_moment(s, width):
    """First moment of the smoothing kernel over the fluid side, ``mu_1`` (length, D).

    Boundary data immersion's first-order correction (Maertens & Weymouth 2015, eq.
    14): with the kernel ``K(x) = (1 + cos(pi x / w)) / (2 w)`` on ``|x| < w`` and
    ``s`` the signed distance (positive in the fluid), ``mu_1(s) = int_{-s}^{w} x K(x)
    dx = w [(1 - z^2)/4 - (z sin(pi z) + (1 + cos(pi z)) / pi) / (2 pi)]``, ``z = s /
    w``. It is zero outside the band and ``w (1/4 - 1/pi^2)`` on the surface.
    """
    z = np.clip(s / width, -1.0, 1.0)
    return width * (
        0.25 * (1 - z**2)
        - 0.5 * (z * np.sin(np.pi * z) + (1 + np.cos(np.pi * z)) / np.pi) / np.pi
    )


def smooth_step_slope(s, width):
    """Derivative of :func:`smooth_step` with respect to ``s`` (non-positive)."""
    z = s / width
    inside = np.abs(z) < 1
    return np.where(inside, -(1 + np.cos(np.pi * z)) / (2 * width), 0.0)


def rotation_direction(circle: Circle, x, y):
    """Rigid-rotation velocity per unit surface speed: ``(u, v)`` for rotation rate 1.

    A rotation rate ``eps`` (surface speed over U, Fan et al. 2020 §2: ``eps = omega d /
    2U``) is counter-clockwise for ``eps > 0``. Inside the circle this is ``omega x r``;
    outside, in the smoothing band, the speed is held at the surface speed, so that the
    band does not move faster than the wall it stands for.
    """
    dx = x - circle.x
    dy = y - circle.y
    rho = np.maximum(np.hypot(dx, dy), circle.r)
    return -dy / rho, dx / rho


def check_layout(bodies, length, height, width):
    """Raise ValueError if a body leaves the domain or two solid discs overlap."""
    for b in bodies:
        margin = b.r + 2 * width
        if not (margin <= b.x <= length - margin and margin <= b.y <= height - margin):
            raise ValueError(
                f"body {b.name!r} at ({b.x:g}, {b.y:g}) with d = {b.d:g} does not fit "
                f"inside the {length:g} x {height:g} domain with its {width:g} D "
                "smoothing band and one cell to spare"
            )
    for i, a in enumerate(bodies):
        for b in bodies[i + 1 :]:
            gap = np.hypot(a.x - b.x, a.y - b.y) - a.r - b.r
            if gap < 0:
                raise ValueError(
                    f"bodies {a.name!r} and {b.name!r} overlap: their surfaces are "
                    f"{gap:.4g} D apart (must be >= 0)"
                )


class BandOverlapWarning(UserWarning):
    """Two bodies' smoothing bands overlap: the split of their forces is not checked.

    Its message is :func:`band_overlap_note`'s one line; ``brinkman.make_penalisation``
    emits it once per process for each distinct note."""


def band_overlap_note(bodies, width, h) -> str | None:
    """The one-line note of :class:`BandOverlapWarning` for ``bodies`` with smoothing
    half-width ``width`` (D) on cells of ``h`` (D), or None when no bands overlap: the
    pairs, their gaps in cells and what follows (``overlapping_bands``)."""
    pairs = overlapping_bands(bodies, width)
    if not pairs:
        return None
    names = ", ".join(f"{a}/{b} (gap {g / h:.2f} cells)" for a, b, g in pairs)
    return (
        f"smoothing bands overlap: {names}; forces split by mask share; see "
        "VALIDATION.md"
    )


def overlapping_bands(bodies, width):
    """Pairs of bodies whose smoothing bands (half-width ``width`` D each) overlap:
    ``[(name_a, name_b, gap in D)]`` with ``gap < 2 width``.

    Where the bands overlap, a cell belongs to both masks and the penalisation's
    reaction there is divided by mask share (``brinkman.make_penalisation``), so part of
    one body's forcing is booked on the other. The sum of the two is checked by the
    control-volume balance (``jaxflow.momentum``, VALIDATION.md: 0.002 in Cd); the split
    is not, and no control volume fits between such bodies.
    """
    pairs = []
    for i, a in enumerate(bodies):
        for b in bodies[i + 1 :]:
            gap = float(np.hypot(a.x - b.x, a.y - b.y) - a.r - b.r)
            if gap < 2 * width:
                pairs.append((a.name, b.name, gap))
    return pairs
