"""Figures of a flow-control run folder, after Fan et al. (2020), Figs. 3-5.

* ``learning_curve.png``: Cd, Cl and the actions per episode (mean over the late
  window ``t >= t_start + t_settle``); one seed: its line with the within-episode
  +-1 std band; several: the mean over seeds with a +-1 std band over seeds, and each
  seed thin; the deterministic evaluation's late-window values (``--eval-every``) as
  squares. Cd0 and Cd* as dashed lines (Fig. 3a): a static sweep's of the same flow,
  or the run's own two static points
  (``experiments.flowrl.reference.static_reference``).
* ``traces.png``: Cd and the rotation rates against time in chosen episodes (Fig. 3d).
* ``power_gain.png`` (power task): eta per episode beside the static eta curve along
  eps1 = -eps2 (Fig. 4a).
* ``vorticity_episode_NNN.png``: drawn during the run (``experiments.plots``); listed
  by :func:`all_figures` with the rest.

Episode axes carry whole episodes only.

Everything is read back from the run folder (``metrics.csv``, ``traces/``), so a
figure can be redrawn from a finished run without the training state. ``settings``
is the run's ``experiments.flowrl.settings.Settings`` (the tank's runs give their own
settings with the fields the figures read: ``preset``, ``reward``, ``filter``,
``one_action``, ``eps_max``, ``t_start``).
"""

from __future__ import annotations

import pathlib

import numpy as np

from experiments.flowrl.records import read_metrics
from experiments.flowrl.reference import reference_label
from experiments.plots import pyplot


def _plt():
    return pyplot()


def _whole_episodes(ax):
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _at_eps(best: dict) -> str:
    if best.get("eps1") is None or best.get("eps2") is None:
        return ""
    return f" at ε = ({best['eps1']:g}, {best['eps2']:g})"


def _t_late(settings) -> float:
    """Where the late window begins (``t_start + t_settle``; 5 D/U if the settings
    have no ``t_settle``)."""
    return settings.t_start + getattr(settings, "t_settle", 5.0)


def _table(run_dir: pathlib.Path):
    rows = read_metrics(run_dir / "metrics.csv")
    episodes = sorted({r["episode"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    table = {
        k: np.full((len(episodes), len(seeds)), np.nan)
        for k in rows[0]
        if k not in ("episode", "seed")
    }
    for r in rows:
        for k in table:
            table[k][r["episode"] - 1, r["seed"]] = r[k]
    return np.asarray(episodes), table


def learning_curve(run_dir, settings, ref=None, path=None):
    plt = _plt()
    run_dir = pathlib.Path(run_dir)
    episodes, t = _table(run_dir)
    n_seeds = t["cd_late_mean"].shape[1]
    panels = [("cd", "Cd"), ("cl", "Cl"), ("eps1", "ε1"), ("eps2", "ε2")]
    if settings.one_action:
        panels = panels[:2] + [("eps2", "ε2 = −ε1")]
    fig, axes = plt.subplots(
        len(panels), 1, figsize=(7, 2.2 * len(panels)), sharex=True
    )
    for ax, (q, label) in zip(axes, panels, strict=True):
        mean, std = t[f"{q}_late_mean"], t[f"{q}_late_std"]
        if n_seeds == 1:
            ax.plot(episodes, mean[:, 0], "o-", color="C0", label="seed 0")
            ax.fill_between(
                episodes,
                mean[:, 0] - std[:, 0],
                mean[:, 0] + std[:, 0],
                color="C0",
                alpha=0.25,
                label="±1 std within episode",
            )
        else:
            m, s = mean.mean(axis=1), mean.std(axis=1)
            ax.plot(episodes, mean, color="C0", lw=0.6, alpha=0.4)
            ax.plot(episodes, m, "o-", color="C0", label=f"mean of {n_seeds} seeds")
            ax.fill_between(
                episodes,
                m - s,
                m + s,
                color="C0",
                alpha=0.25,
                label="±1 std over seeds",
            )
        ev = t.get(f"eval_{q}_late_mean")
        if ev is not None and np.isfinite(ev).any():
            shown = np.isfinite(ev).any(axis=1)
            ax.plot(
                episodes[shown],
                np.nanmean(ev[shown], axis=1),
                "s--",
                color="C2",
                ms=4,
                lw=0.8,
                label="deterministic policy"
                + ("" if n_seeds == 1 else f" (mean of {n_seeds} seeds)"),
            )
        if q == "cd" and ref is not None:
            ax.axhline(
                ref["cd0"],
                color="k",
                ls="--",
                lw=1,
                label=f"Cd0 = {ref['cd0']:.3f} ({reference_label(ref)})",
            )
            ax.axhline(
                ref["best"]["cd"],
                color="C3",
                ls="--",
                lw=1,
                label=f"Cd* = {ref['best']['cd']:.3f}{_at_eps(ref['best'])}",
            )
        if q.startswith("eps"):
            ax.set_ylim(-1.1 * settings.eps_max, 1.1 * settings.eps_max)
        ax.set_ylabel(label)
        ax.legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("episode")
    _whole_episodes(axes[-1])
    axes[0].set_title(
        f"TD3, {settings.preset}, reward {settings.reward}, filter {settings.filter}"
        f", mean over t ≥ {_t_late(settings):g}"
    )
    path = pathlib.Path(path or run_dir / "learning_curve.png")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def chosen_episodes(n: int) -> list[int]:
    """First, a middle one and the last (1-based, distinct)."""
    return sorted({1, max(1, (n + 1) // 2), n})


def traces(run_dir, settings, episodes=None, seed=0, path=None):
    plt = _plt()
    run_dir = pathlib.Path(run_dir)
    files = sorted((run_dir / "traces").glob("episode_*.npz"))
    if not files:
        return None
    n = len(files)
    episodes = episodes or chosen_episodes(n)
    fig, (ax_cd, ax_eps) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, e in enumerate(episodes):
        with np.load(run_dir / "traces" / f"episode_{e:03d}.npz") as d:
            tt, cd, eps = d["t"], d["cd"][seed], d["eps"][seed]
        c = f"C{i}"
        ax_cd.plot(tt, cd, color=c, lw=0.8, label=f"episode {e}")
        ax_eps.plot(tt, eps[:, 0], color=c, lw=0.8, label=f"ε1, episode {e}")
        if not settings.one_action:
            ax_eps.plot(tt, eps[:, 1], color=c, lw=0.8, ls=":", label=f"ε2, ep. {e}")
    ax_cd.set_ylabel("Cd")
    ax_eps.set_ylabel("rotation rate ε")
    ax_eps.set_xlabel("t U / D")
    ax_cd.legend(fontsize=7)
    ax_eps.legend(fontsize=7, ncol=2)
    ax_cd.set_title(f"time traces, seed {seed}")
    path = pathlib.Path(path or run_dir / "traces.png")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def power_gain(run_dir, settings, cd0, ref=None, path=None):
    """eta per episode (late window) and the static eta curve along eps1 = -eps2."""
    plt = _plt()
    run_dir = pathlib.Path(run_dir)
    # The late-window means recorded per episode
    # (experiments.flowrl.records.episode_stats).
    episodes, t = _table(run_dir)
    eta, eps2 = t["reward_late_mean"], t["eps2_late_mean"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot(episodes, eta, color="C0", lw=0.6, alpha=0.5)
    ax1.plot(episodes, np.nanmean(eta, axis=1), "o-", color="C0", label="TD3 (mean)")
    if ref is not None and ref.get("eta_max"):
        ax1.axhline(
            ref["eta_max"]["eta"],
            color="C3",
            ls="--",
            label=f"best static η = {ref['eta_max']['eta']:.3f}",
        )
        curve = ref["eta_curve"]
        ax2.plot(curve["eps2"], curve["eta"], "s-", color="0.4", label="static sweep")
    ax2.plot(eps2[-1], eta[-1], "o", color="C0", label="TD3, last episode (per seed)")
    ax1.set_xlabel("episode")
    _whole_episodes(ax1)
    ax1.set_ylabel(f"η (mean over t ≥ {_t_late(settings):g})")
    ax1.legend(fontsize=8)
    ax2.set_xlabel("ε2 = −ε1")
    ax2.set_ylabel("η")
    ax2.legend(fontsize=8)
    ax1.set_title(f"power gain, Cd0 = {cd0:.3f}")
    path = pathlib.Path(path or run_dir / "power_gain.png")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def all_figures(run_dir, settings, times, ref=None, cd0=None):
    """Every figure the run folder supports, drawn now, and the vorticity snapshots
    drawn during the run; returns their paths."""
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "metrics.csv").is_file():
        return []
    out = [learning_curve(run_dir, settings, ref), traces(run_dir, settings)]
    if settings.reward == "power":
        out.append(power_gain(run_dir, settings, cd0, ref))
    out.extend(sorted(run_dir.glob("vorticity_episode_*.png")))
    return [p for p in out if p is not None]


def compare_runs(
    run_dirs,
    labels,
    ref=None,
    path=None,
    title="",
    cd_label="Cd (true, late window)",
):
    """Learning curves of several runs (mean over seeds, +-1 std over seeds) on one
    figure: Cd and Cl in the late window against episodes (the Kalman ablation)."""
    plt = _plt()
    fig, (ax_cd, ax_cl) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for i, (run_dir, label) in enumerate(zip(run_dirs, labels, strict=True)):
        episodes, t = _table(pathlib.Path(run_dir))
        for ax, q in ((ax_cd, "cd"), (ax_cl, "cl")):
            x = t[f"{q}_late_mean"]
            m, s = x.mean(axis=1), x.std(axis=1)
            ax.plot(episodes, m, "o-", color=f"C{i}", label=label)
            ax.fill_between(episodes, m - s, m + s, color=f"C{i}", alpha=0.2)
    if ref is not None:
        ax_cd.axhline(ref["cd0"], color="k", ls="--", lw=1, label="Cd0")
        ax_cd.axhline(ref["best"]["cd"], color="C3", ls="--", lw=1, label="Cd*")
    ax_cd.set_ylabel(cd_label)
    ax_cl.set_ylabel("Cl")
    ax_cl.set_xlabel("episode")
    _whole_episodes(ax_cl)
    ax_cd.legend(fontsize=8)
    ax_cd.set_title(title)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
