"""The figures of the gradient runs: the static descent on the sweep's Cd map
(``gradient_static.png``), the policy's learning curve against TD3's
(``gradient_policy.png``) and the gradient's norm and agreement against the window
length (``gradient_norms.png``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from experiments.plots import pyplot

if TYPE_CHECKING:
    from experiments.gradient.settings import PolicySettings, WindowsSettings
    from experiments.gradient.td3 import TD3Run


def static_figure(path, history, sweep, eps_max, title):
    """The objective and eps per iteration, and the path on the static Cd map of
    ``sweep`` (its summary and table rows; None: the path alone)."""
    plt = pyplot()

    it = [h["iteration"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot(it, [h["cd"] for h in history], "o-")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("mean Cd (objective)")
    axes[1].plot(it, [h["eps1"] for h in history], "o-", label="ε1")
    axes[1].plot(it, [h["eps2"] for h in history], "s-", label="ε2")
    axes[1].set_xlabel("iteration")
    axes[1].legend()
    ax = axes[2]
    if sweep is not None:
        _, rows = sweep
        e1 = np.unique([r["eps1"] for r in rows])
        e2 = np.unique([r["eps2"] for r in rows])
        cd = np.full((e2.size, e1.size), np.nan)
        for r in rows:
            cd[np.searchsorted(e2, r["eps2"]), np.searchsorted(e1, r["eps1"])] = r[
                "cd_mean"
            ]
        if min(cd.shape) > 1:
            c = ax.contourf(e1, e2, cd, levels=20, cmap="viridis")
            fig.colorbar(c, ax=ax, label="static mean Cd (sweep)")
    ax.plot([h["eps1"] for h in history], [h["eps2"] for h in history], "w.-")
    ax.plot(history[-1]["eps1"], history[-1]["eps2"], "r*", ms=12)
    ax.set_xlim(-eps_max, eps_max)
    ax.set_ylim(-eps_max, eps_max)
    ax.set_xlabel("ε1")
    ax.set_ylabel("ε2")
    fig.suptitle(title)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def policy_figure(path, episodes, windows, ref, td3: TD3Run | None,
                  settings: PolicySettings, late: float):
    """The late mean Cd per episode (TD3's seeds, the sweep's Cd0 and Cd* beside it;
    ``late``: where the late window starts), the window means of eps with the
    gradient norm, and their path in (eps1, eps2)."""
    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    ax = axes[0]
    ep = [e["episode"] for e in episodes]
    ax.plot(ep, [e["cd_late_mean"] for e in episodes], "o-", color="C1",
            label=f"gradient policy (k = {settings.window})")
    if td3 is not None:
        rows = td3.rows
        for i, s in enumerate(sorted({int(r["seed"]) for r in rows})):
            mine = [r for r in rows if int(r["seed"]) == s]
            ax.plot([int(r["episode"]) for r in mine],
                    [float(r["cd_late_mean"]) for r in mine], "-", color="C0",
                    lw=0.8, alpha=0.7, label="TD3 seeds" if i == 0 else None)
    if ref is not None:
        ax.axhline(ref["cd0"], color="k", ls="--", lw=1, label="Cd0 (sweep)")
        ax.axhline(ref["cd_best"], color="C3", ls="--", lw=1, label="Cd* (sweep)")
        ax.axhline(ref["threshold_95"], color="C3", ls=":", lw=1, label="95 %")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"mean Cd, t ≥ {late:g}")
    ax.legend(fontsize=7)
    ax = axes[1]
    x = np.arange(1, len(windows) + 1)
    ax.plot(x, [w["eps1_mean"] for w in windows], label="ε1")
    ax.plot(x, [w["eps2_mean"] for w in windows], label="ε2")
    ax.set_xlabel("window (gradient step)")
    ax.set_ylabel("mean ε over the window")
    ax2 = ax.twinx()
    ax2.semilogy(x, [w["grad_norm"] for w in windows], color="0.6", lw=0.6)
    ax2.set_ylabel("gradient norm", color="0.5")
    ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot([w["eps1_mean"] for w in windows], [w["eps2_mean"] for w in windows],
            ".-", color="C1", ms=3)
    if ref is not None:
        ax.plot(*ref["eps_best"], "r*", ms=12, label="sweep's best")
        ax.legend(fontsize=7)
    lim = 1.05 * settings.eps_max
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("ε1")
    ax.set_ylabel("ε2")
    ax.set_title("path of the window means")
    fig.suptitle(f"closed-loop policy by gradient, {settings.preset}")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def windows_figure(path, rows, settings: WindowsSettings):
    """The gradient's norm (median, min-max over starts) and its mean cosine between
    starts and to the longest window, against the window length."""
    plt = pyplot()

    k = [r["window"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(k, [r["norm_median"] for r in rows], "o-", label="median norm")
    ax.fill_between(k, [r["norm_min"] for r in rows], [r["norm_max"] for r in rows],
                    alpha=0.25, label="min–max over starts")
    ax.set_xlabel("window k (actions)")
    ax.set_ylabel("|dJ/dθ|")
    ax2 = ax.twinx()
    ax2.semilogx(k, [r["cosine_mean"] for r in rows], "s--", color="C3",
                 label="between starts")
    ax2.semilogx(k, [r["cosine_to_longest"] for r in rows], "^:", color="C2",
                 label=f"to k = {max(k)}, same start")
    ax2.set_ylabel("mean cosine")
    ax2.legend(fontsize=7, loc="lower right")
    ax2.set_ylim(-1, 1)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"gradient of the window objective, {settings.preset}")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
