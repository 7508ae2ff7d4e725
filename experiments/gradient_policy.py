"""The closed-loop policy by gradient, and the gradient-norm study: the library behind
``python -m experiments.gradient_control policy`` and ``... windows``.

The task is the main job's (Fan et al., arXiv 2003.03419, Sec. 3.1: from the developed
wake at t = 80 D/U, 417 actions of 16 solver steps, reward -sgn(Cd) Cd^2 of the main
cylinder); the learner is ``agents.bptt`` (TD3's actor, trained by truncated
backpropagation through the solver). ``run_policy`` writes a run folder like the main
job's and compares with a TD3 run folder and the static sweep; ``run_windows``
measures the gradient's norm and agreement against the window length.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time

import numpy as np

from experiments.flow_control import read_metrics, sweep_reference, write_rows

#: Mean drag is measured over t >= t_start + LATE (the main job's criterion), or over
#: the second half of an episode shorter than 2 LATE.
LATE = 5.0


@dataclasses.dataclass(frozen=True)
class PolicySettings:
    preset: str = "paper"
    cells_per_d: int | None = None
    t_start: float = 80.0
    t_end: float = 130.0
    eps_max: float = 5.0
    window: int = 16
    learning_rate: float = 1e-3
    clip_norm: float | None = None
    episodes: int = 6
    seed: int = 0

    def __post_init__(self):
        from experiments.flow_control import PRESETS

        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.episodes < 1 or self.window < 1:
            raise ValueError("episodes and window must be >= 1")
        if not (math.isfinite(self.eps_max) and self.eps_max > 0):
            raise ValueError(f"eps_max must be positive, got {self.eps_max!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError("learning_rate must be positive and finite")

    def task(self):
        from jaxflow.config import PRESETS
        from jaxflow.envs.cylinders import CylinderTask

        changes = {} if self.cells_per_d is None else {"cells_per_d": self.cells_per_d}
        return CylinderTask(
            flow=PRESETS[self.preset](**changes), t_start=self.t_start,
            t_end=self.t_end,
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _numbers(row: dict) -> dict:
    return {k: int(v) if k in ("episode", "window") else float(v)
            for k, v in row.items()}


def late_start(task) -> float:
    return task.t_start + min(LATE, 0.5 * (task.t_end - task.t_start))


def late_mask(task, n: int) -> np.ndarray:
    """Steps of an ``n``-action episode that end at t >= :func:`late_start`."""
    t_end_of_action = task.t_start + task.action_dt * np.arange(1, n + 1)
    return t_end_of_action >= late_start(task) - 1e-9


def first_at(values, threshold: float) -> int | None:
    """1-based index of the first value <= threshold, or None."""
    for i, v in enumerate(values):
        if v <= threshold:
            return i + 1
    return None


def reference(flow, path=None) -> dict | None:
    """The static sweep of the same flow (``runs/sweep-<name>`` or ``path``,
    ``flow_control.sweep_reference``): Cd0, Cd* and the 95 % threshold
    ``Cd0 - 0.95 (Cd0 - Cd*)``; None if there is none."""
    s = sweep_reference(flow, path)
    if s is None:
        return None
    cd0, best = s["cd0"], s["best"]["cd"]
    return {"folder": s["folder"], "cd0": cd0, "cd_best": best,
            "eps_best": [s["best"]["eps1"], s["best"]["eps2"]],
            "threshold_95": cd0 - 0.95 * (cd0 - best)}


def td3_comparison(td3_dir, threshold: float | None) -> dict:
    """Per seed of a main-job run folder: the first episode whose late mean Cd is
    within 95 % (``threshold``), the wall time to it (the run's episodes are one
    vmapped program over its seeds, so a wall time is that of all its seeds), and the
    last episode's Cd."""
    td3_dir = pathlib.Path(td3_dir)
    rows = read_metrics(td3_dir / "metrics.csv")
    settings = json.loads((td3_dir / "config.json").read_text())["settings"]
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    wall = {int(r["episode"]): float(r["wall_s"]) for r in rows}
    cumulative = np.cumsum([wall[e] for e in episodes])
    out = {"folder": str(td3_dir), "seeds": len(seeds), "episodes": len(episodes),
           "per_seed": []}
    for s in seeds:
        cd = [float(r["cd_late_mean"]) for r in rows if int(r["seed"]) == s]
        first = None if threshold is None else first_at(cd, threshold)
        out["per_seed"].append({
            "seed": s,
            "first_episode_at_95": first,
            "wall_s_to_95": None if first is None else float(cumulative[first - 1]),
            "final_cd_late": cd[-1],
            "best_cd_late": min(cd),
        })
    out["wall_s_per_episode_median"] = float(np.median([wall[e] for e in episodes]))
    out["settings"] = {k: settings.get(k) for k in ("preset", "seeds", "episodes")}
    return out


def run_policy(settings: PolicySettings, run_dir, *, td3_dir=None, ref_path=None,
               progress=True, resume=False) -> dict:
    """Train the gradient policy episode by episode into ``run_dir``.

    Writes ``config.json``, ``windows.csv`` (after every window), ``metrics.csv`` and
    ``traces/episode_NNN.npz`` (after every episode), a checkpoint after every episode
    (``resume=True`` continues from it), ``summary.json`` and ``gradient_policy.png``.
    Returns the summary.
    """
    import jax

    from agents import checkpoint
    from agents.bptt import BPTTConfig, init_state, make_bptt, run_episode
    from agents.checkpoint import atomic_write
    from jaxflow.envs.cylinders import make_cylinder_env

    run_dir = pathlib.Path(run_dir)
    config_path = run_dir / "config.json"
    if resume:
        if not config_path.is_file():
            raise ValueError(f"--resume {run_dir}: no run there")
        stored = json.loads(config_path.read_text())["settings"]
        if stored != json.loads(json.dumps({**settings.to_dict(),
                                            "episodes": stored["episodes"]})):
            raise ValueError(f"--resume {run_dir}: the stored settings differ")
    elif (run_dir / "summary.json").exists() or checkpoint.exists(run_dir):
        raise ValueError(f"{run_dir} already holds a run; choose another --run-dir "
                         "or --resume it")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "traces").mkdir(exist_ok=True)
    task = settings.task()
    env = make_cylinder_env(task, progress=progress)
    params = env.default_params._replace(eps_max=settings.eps_max)
    config = BPTTConfig(window=settings.window, learning_rate=settings.learning_rate,
                        clip_norm=settings.clip_norm)
    bptt = make_bptt(env, params, config, task.n_actions)
    state = init_state(bptt, jax.random.key(settings.seed))
    ref = reference(task.flow, ref_path)
    windows, episodes = [], []
    if resume and checkpoint.exists(run_dir):
        saved = checkpoint.restore(run_dir, {**state._asdict()})
        state = type(state)(**saved)
        state = state._replace(episode=int(state.episode))
        windows = [_numbers(r) for r in read_metrics(run_dir / "windows.csv")
                   if int(r["episode"]) <= state.episode]
        episodes = [_numbers(r) for r in read_metrics(run_dir / "metrics.csv")
                    if int(r["episode"]) <= state.episode]
    atomic_write(config_path, json.dumps({
        "settings": settings.to_dict(), "flow": task.flow.to_dict(),
        "bptt": dataclasses.asdict(config), "n_actions": task.n_actions,
        "reference": ref}, indent=2).encode())
    late = late_mask(task, task.n_actions)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=settings.episodes * math.ceil(task.n_actions / config.window),
                   initial=state.episode * math.ceil(task.n_actions / config.window),
                   desc="gradient policy", unit="window")

    def on_window(r):
        windows.append({
            "episode": r.episode, "window": r.window, "loss": r.loss,
            "grad_norm": r.grad_norm, "cd_mean": float(r.logs["cd"].mean()),
            "eps1_mean": float(r.logs["eps"][:, 0].mean()),
            "eps2_mean": float(r.logs["eps"][:, 1].mean()), "wall_s": r.wall_s,
        })
        write_rows(run_dir / "windows.csv", windows)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(ep=r.episode, cd=f"{windows[-1]['cd_mean']:+.3f}",
                            eps=f"({windows[-1]['eps1_mean']:+.2f},"
                                f"{windows[-1]['eps2_mean']:+.2f})",
                            g=f"{r.grad_norm:.2g}")

    while state.episode < settings.episodes:
        t0 = time.perf_counter()
        state, results = run_episode(bptt, env, params, state, on_window)
        wall = time.perf_counter() - t0
        logs = {k: np.concatenate([r.logs[k] for r in results]) for k in
                ("cd", "cl", "eps", "reward", "action")}
        np.savez(run_dir / "traces" / f"episode_{state.episode:03d}.npz",
                 t=task.t_start + task.action_dt * np.arange(1, task.n_actions + 1),
                 **logs)
        episodes.append({
            "episode": state.episode,
            "cd_all_mean": float(logs["cd"].mean()),
            "cd_late_mean": float(logs["cd"][late].mean()),
            "cd_late_std": float(logs["cd"][late].std()),
            "cl_late_mean": float(logs["cl"][late].mean()),
            "eps1_late_mean": float(logs["eps"][late, 0].mean()),
            "eps2_late_mean": float(logs["eps"][late, 1].mean()),
            "return": float(logs["reward"].sum()),
            "grad_norm_median": float(np.median([r.grad_norm for r in results])),
            "wall_s": wall,
        })
        write_rows(run_dir / "metrics.csv", episodes)
        checkpoint.save(run_dir, state._asdict(), {"episode": state.episode})
    if bar is not None:
        bar.close()
    summary = summarise_policy(episodes, ref, td3_dir)
    summary["settings"] = settings.to_dict()
    atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2).encode())
    policy_figure(run_dir / "gradient_policy.png", episodes, windows, ref, td3_dir,
                  settings)
    return summary


def summarise_policy(episodes: list[dict], ref: dict | None, td3_dir) -> dict:
    cd = [e["cd_late_mean"] for e in episodes]
    cumulative = np.cumsum([e["wall_s"] for e in episodes])
    threshold = None if ref is None else ref["threshold_95"]
    first = None if threshold is None else first_at(cd, threshold)
    out = {
        "episodes": len(episodes),
        "final_cd_late": cd[-1],
        "best_cd_late": min(cd),
        "final_eps_late": [episodes[-1]["eps1_late_mean"],
                           episodes[-1]["eps2_late_mean"]],
        "first_episode_at_95": first,
        "wall_s_to_95": None if first is None else float(cumulative[first - 1]),
        "wall_s_per_episode_median": float(np.median([e["wall_s"] for e in episodes])),
        "reference": ref,
    }
    if ref is not None:
        out["final_fraction_of_reduction"] = (ref["cd0"] - cd[-1]) / (
            ref["cd0"] - ref["cd_best"])
    if td3_dir is not None:
        out["td3"] = td3_comparison(td3_dir, threshold)
    return out


def policy_figure(path, episodes, windows, ref, td3_dir, settings):
    from experiments.plots import pyplot

    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    ax = axes[0]
    ep = [e["episode"] for e in episodes]
    ax.plot(ep, [e["cd_late_mean"] for e in episodes], "o-", color="C1",
            label=f"gradient policy (k = {settings.window})")
    if td3_dir is not None:
        rows = read_metrics(pathlib.Path(td3_dir) / "metrics.csv")
        for s in sorted({int(r["seed"]) for r in rows}):
            mine = [r for r in rows if int(r["seed"]) == s]
            ax.plot([int(r["episode"]) for r in mine],
                    [float(r["cd_late_mean"]) for r in mine], "-", color="C0",
                    lw=0.8, alpha=0.7, label="TD3 seeds" if s == 0 else None)
    if ref is not None:
        ax.axhline(ref["cd0"], color="k", ls="--", lw=1, label="Cd0 (sweep)")
        ax.axhline(ref["cd_best"], color="C3", ls="--", lw=1, label="Cd* (sweep)")
        ax.axhline(ref["threshold_95"], color="C3", ls=":", lw=1, label="95 %")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"mean Cd, t ≥ {late_start(settings.task()):g}")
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


def run_windows(settings: PolicySettings, run_dir, windows, *, starts: int = 5,
                spacing: int = 80, progress=True) -> list[dict]:
    """The gradient of the window objective for each window length, at the initial
    actor, from ``starts`` states ``spacing`` actions apart along the initial
    policy's own trajectory from the developed wake. Writes ``windows_study.csv``,
    ``summary.json`` and ``gradient_norms.png``; returns the rows."""
    import jax

    from agents.bptt import (
        BPTTConfig,
        cosine_to,
        init_state,
        make_bptt,
        window_gradients,
    )
    from agents.checkpoint import atomic_write
    from jaxflow.envs.cylinders import make_cylinder_env

    run_dir = pathlib.Path(run_dir)
    if (run_dir / "windows_study.csv").exists():
        raise ValueError(f"{run_dir} already holds a study; choose another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    task = settings.task()
    if (starts - 1) * spacing + max(windows) > task.n_actions:
        raise ValueError(
            f"{starts} starts {spacing} actions apart and a window of {max(windows)} "
            f"do not fit the episode of {task.n_actions} actions")
    env = make_cylinder_env(task, progress=progress)
    params = env.default_params._replace(eps_max=settings.eps_max)

    def bptt_for(k):
        return make_bptt(env, params, BPTTConfig(window=k), task.n_actions)

    base = bptt_for(1)
    actor = init_state(base, jax.random.key(settings.seed)).params
    step = jax.jit(lambda s, o, key: env.step(key, s, base.act(actor, o), params)[:2])
    key = jax.random.key(settings.seed + 1)
    obs, s = env.reset(key, params)
    points = []
    for j in range((starts - 1) * spacing + 1):
        if j % spacing == 0:
            points.append((s, obs))
        obs, s = step(s, obs, jax.random.fold_in(key, j))
    rows, grads = [], {}
    for k in windows:
        t0 = time.perf_counter()
        row = window_gradients(bptt_for, actor, points, [k], key, keep=grads)[0]
        row["window_t"] = k * task.action_dt
        rows.append(row)
        write_rows(run_dir / "windows_study.csv", rows)
        if progress:
            print(f"k = {k:4d} ({k * task.action_dt:5.2f} D/U): gradient norm median "
                  f"{row['norm_median']:.3g} [{row['norm_min']:.3g}, "
                  f"{row['norm_max']:.3g}], snr {row['snr']:.2f}, cosine "
                  f"{row['cosine_mean']:+.2f}, {row['wall_s']:.1f} s per gradient "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    # The bias of a short window: how far its gradient turns from the longest one's.
    longest = grads[max(windows)]
    for row in rows:
        row["cosine_to_longest"] = cosine_to(grads[row["window"]], longest)
    write_rows(run_dir / "windows_study.csv", rows)
    np.savez(run_dir / "gradients.npz", **{f"k{k}": g for k, g in grads.items()})
    atomic_write(run_dir / "summary.json", json.dumps({
        "settings": settings.to_dict(), "starts": starts, "spacing": spacing,
        "rows": rows}, indent=2).encode())
    windows_figure(run_dir / "gradient_norms.png", rows, settings)
    return rows


def windows_figure(path, rows, settings):
    from experiments.plots import pyplot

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
