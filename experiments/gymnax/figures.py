"""The learning curve of a run: the deterministic evaluations and the training
return against episodes."""

from __future__ import annotations

import pathlib

import numpy as np

from experiments.plots import pyplot


def plot_curves(results: dict, path: pathlib.Path) -> pathlib.Path:
    """Deterministic evaluation return per seed and its mean, against episodes."""
    plt = pyplot()

    s = results["settings"]
    episodes = np.asarray(results["eval_episodes"])
    evals = np.asarray(results["eval_return"], dtype=float)
    train = np.asarray(results["train_return"], dtype=float)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(
        np.arange(1, len(train) + 1),
        train.mean(axis=1),
        color="0.6",
        lw=1,
        label="training return (mean over seeds)",
    )
    if len(episodes):
        ax.plot(episodes, evals, color="C0", lw=0.8, alpha=0.4)
        ax.plot(
            episodes,
            evals.mean(axis=1),
            "o-",
            color="C0",
            label=f"deterministic eval (mean of {s['seeds']} seeds)",
        )
    if s["warmup_episodes"]:
        ax.axvspan(0, s["warmup_episodes"], color="0.9", label="random warm-up")
    ax.axhline(-200, color="k", ls=":", lw=0.8, label="target -200")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(
        f"TD3 on {s['env']}, {s['protocol']} protocol "
        f"(lr {s['lr']:g}, batch {s['batch']})"
    )
    ax.legend(loc="lower right", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
