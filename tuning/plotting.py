"""Figures of a tuning run (nothing numeric imports this module)."""

from __future__ import annotations

import numpy as np

import formation_jax as fj
from formation_jax.plotting import pyplot


def tuning_figure(result, path):
    """Loss and margin against step; follower errors before and after (one validation state)."""
    plt = pyplot()
    h = result.history
    steps = np.array([r["step"] for r in h])
    loss = np.array([r["loss"] for r in h], dtype=float)
    margin = np.array([r["margin"] for r in h], dtype=float)
    vs = [(r["step"], r["val_loss"]) for r in h if r["val_loss"] != ""]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    ax.plot(steps, loss, label="training loss (with barrier)")
    if vs:
        ax.plot(*zip(*vs), "o-", label="validation loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend()
    ax.grid(alpha=0.3)
    ax = axes[1]
    ax.plot(steps, margin)
    ax.axhline(result.config.margin_floor, color="r", ls="--", label="floor")
    ax.set_xlabel("step")
    ax.set_ylabel("contractivity margin")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    sc = result.scenario
    x0 = tuple(a[0] for a in sc.initial_states(result.config.seed + 10_000, 1))
    ax = axes[2]
    for gains, style, name in ((sc.gains, "--", "start"), (result.gains, "-", "tuned")):
        tr = fj.simulate(sc.network, x0, gains, num_saves=401, rtol=1e-7, atol=1e-7)
        err = np.linalg.norm(np.asarray(tr.q_err), axis=-1)
        for c, i in enumerate((1, 2)):
            ax.semilogy(np.asarray(tr.t), err[:, i], style, color=f"C{c}", label=f"follower {i}, {name}")
    ax.set_xlabel("t [h]")
    ax.set_ylabel("|q error| [km]")
    ax.set_ylim(1e-8, None)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
