"""The static maps of Fan et al. (arXiv 2003.03419), Fig. 2, one study per preset
(``sweep-paper``, ``sweep-published_code``): one run of ``experiments.static_sweep``,
13 x 13 at full size; its table of Cd0, Cd*, the best point, η along ε2 = −ε1."""

from __future__ import annotations

import functools
import pathlib

from experiments.studies.common import Part, Study, size, summary, table


def study(preset: str) -> Study:
    return Study(
        f"sweep-{preset}",
        f"the static map of Fig. 2 (13 × 13 at full size), preset {preset}",
        functools.partial(parts, preset),
        tables,
    )


def parts(preset: str, small: bool, _folder: pathlib.Path) -> list[Part]:
    s = size(small)
    return [
        Part(
            "sweep",
            "experiments.static_sweep",
            ("--preset", preset, "--n", str(s.sweep_n), *s.flow, *s.sweep_window),
        )
    ]


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = summary(folder / parts[0].name)
    best = s["best"]
    rows = [
        ["Cd0 (ε = 0)", s["cd0"]],
        [f"Cd* (best point, ε1 = {best['eps1']:g}, ε2 = {best['eps2']:g})", best["cd"]],
        ["Cl at the best point", best.get("cl")],
        ["points with negative drag", s.get("negative_drag_points")],
    ]
    if s.get("eta_max"):
        e = s["eta_max"]
        rows.append([f"η max along ε2 = −ε1 (at ε2 = {e['eps2']:g})", e["eta"]])
    text = table(["quantity", "value"], rows)
    curve = s.get("eta_curve") or {}
    if curve.get("eps2"):
        text += "\nAlong ε2 = −ε1 (C_f = " + f"{s.get('c_f', float('nan')):.4f}):\n\n"
        text += table(
            ["ε2 = −ε1", "Cd", "η"],
            [
                [f"{e:g}", cd, eta]
                for e, cd, eta in zip(
                    curve["eps2"], curve["cd"], curve["eta"], strict=True
                )
            ],
        )
    return text
