"""The uniform staggered (MAC) grid.

Lengths are in units of the main cylinder's diameter D, velocities in units of the
free stream U, times in D/U (the non-dimensionalisation of Fan et al. 2020, §2).

Staggering (Harlow & Welch 1965, as in Lily-Pad / WaterLily), with ``h`` the cell size
and cells indexed ``i = 0..nx-1``, ``j = 0..ny-1``:

* ``p[i, j]`` at the cell centre ``((i + 1/2) h, (j + 1/2) h)``, shape ``(nx, ny)``;
* ``u[i, j]`` on the x-face ``(i h, (j + 1/2) h)``, shape ``(nx + 1, ny)``; ``u[0]`` is
the
  inflow face and ``u[nx]`` the outflow face;
* ``v[i, j]`` on the y-face ``((i + 1/2) h, j h)``, shape ``(nx, ny + 1)``; ``v[:, 0]``
and
  ``v[:, ny]`` lie on the bottom and top walls.

No ghost cells are stored: boundary conditions are applied by padding when a stencil
needs them (see ``operators.pad_velocity``).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Grid:
    """A rectangle ``[0, nx h] x [0, ny h]`` split into square cells of side ``h``."""

    nx: int
    ny: int
    h: float

    def __post_init__(self):
        for name in ("nx", "ny"):
            n = getattr(self, name)
            if not isinstance(n, (int, np.integer)) or n < 4:
                raise ValueError(f"Grid.{name} must be an integer >= 4, got {n!r}")
        if not (self.h > 0 and np.isfinite(self.h)):
            raise ValueError(f"Grid.h must be positive and finite, got {self.h!r}")

    @classmethod
    def from_domain(cls, length: float, height: float, cells_per_d: int) -> Grid:
        """A grid of ``cells_per_d`` cells per D over a ``length x height`` domain (in
        D)."""
        if not isinstance(cells_per_d, (int, np.integer)) or cells_per_d <= 0:
            raise ValueError(
                f"cells_per_d must be a positive integer, got {cells_per_d!r}"
            )
        if not (length > 0 and height > 0):
            raise ValueError(f"domain must be positive, got {length} x {height}")
        nx = round(length * cells_per_d)
        ny = round(height * cells_per_d)
        if (
            abs(nx - length * cells_per_d) > 1e-9
            or abs(ny - height * cells_per_d) > 1e-9
        ):
            raise ValueError(
                f"domain {length} x {height} D is not a whole number of cells at "
                f"{cells_per_d} cells per D"
            )
        return cls(int(nx), int(ny), 1.0 / cells_per_d)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nx, self.ny)

    @property
    def length(self) -> float:
        return self.nx * self.h

    @property
    def height(self) -> float:
        return self.ny * self.h

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates ``(x, y)`` of the pressure points, each of shape ``(nx, ny)``."""
        x = (np.arange(self.nx) + 0.5) * self.h
        y = (np.arange(self.ny) + 0.5) * self.h
        return np.meshgrid(x, y, indexing="ij")

    def u_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates of the x-face points, each of shape ``(nx + 1, ny)``."""
        x = np.arange(self.nx + 1) * self.h
        y = (np.arange(self.ny) + 0.5) * self.h
        return np.meshgrid(x, y, indexing="ij")

    def v_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates of the y-face points, each of shape ``(nx, ny + 1)``."""
        x = (np.arange(self.nx) + 0.5) * self.h
        y = np.arange(self.ny + 1) * self.h
        return np.meshgrid(x, y, indexing="ij")

    def nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates of the cell corners, each of shape ``(nx + 1, ny + 1)``."""
        x = np.arange(self.nx + 1) * self.h
        y = np.arange(self.ny + 1) * self.h
        return np.meshgrid(x, y, indexing="ij")
