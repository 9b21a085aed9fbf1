"""Matplotlib figures (nothing numeric imports this module)."""

from __future__ import annotations

import numpy as np

__all__ = ["paper_figure", "plot_errors", "plot_paths", "plot_heatmap", "pyplot"]


def pyplot():
    """matplotlib.pyplot, with the Agg backend unless a notebook or GUI backend is active."""
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        try:
            matplotlib.use("Agg")
        except Exception:  # pragma: no cover - an interactive backend already in use
            pass
    import matplotlib.pyplot as plt

    return plt


def plot_errors(ax_err, ax_u, traj, agents=(1, 2)):
    """Position errors and controls of the given agents against time (the paper's Fig. 'final4')."""
    t = np.asarray(traj.t)
    qe = np.asarray(traj.q_err)
    u = None if traj.u is None else np.asarray(traj.u)
    labels = ("x", "y", "z")
    styles = ("-", "--", ":")
    for k, i in enumerate(agents):
        if i >= qe.shape[1]:
            continue
        for c in range(qe.shape[2]):
            lab = labels[c] if c < 3 else f"q{c}"
            ax_err.plot(t, qe[:, i, c], styles[k % 3], color=f"C{c}", label=f"follower {i}, {lab}")
            if u is not None:
                ax_u.plot(t, u[:, i, c], styles[k % 3], color=f"C{c}", label=f"follower {i}, u_{lab}")
    ax_err.set_xlabel("t [h]")
    ax_err.set_ylabel("position error [km]")
    ax_err.legend(fontsize=7, ncol=2)
    ax_err.grid(alpha=0.3)
    ax_u.set_xlabel("t [h]")
    ax_u.set_ylabel("control [km/h$^2$]")
    ax_u.legend(fontsize=7, ncol=2)
    ax_u.grid(alpha=0.3)


def plot_paths(ax, traj, elev=25, azim=-60):
    """3-D paths of every agent in the Hill frame (the paper's Fig. 'final3')."""
    q = np.asarray(traj.q)
    leaders = np.asarray(traj.leaders)
    for i in range(q.shape[1]):
        kw = dict(color="k", lw=1.6) if leaders[i] else dict(lw=0.8)
        ax.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], **kw)
        ax.scatter(*q[0, i, :3], marker="o", s=8, color="0.4")
    ax.set_xlabel("x [km]")
    ax.set_ylabel("y [km]")
    ax.set_zlabel("z [km]")
    ax.view_init(elev=elev, azim=azim)


def paper_figure(traj, path=None, title=None):
    """Errors and controls of followers 1 and 2, and 3-D paths from two viewing angles."""
    plt = pyplot()
    fig = plt.figure(figsize=(13, 8.5))
    ax_e = fig.add_subplot(2, 2, 1)
    ax_u = fig.add_subplot(2, 2, 2)
    plot_errors(ax_e, ax_u, traj)
    ax_p1 = fig.add_subplot(2, 2, 3, projection="3d")
    ax_p2 = fig.add_subplot(2, 2, 4, projection="3d")
    plot_paths(ax_p1, traj)
    plot_paths(ax_p2, traj, elev=90, azim=-90)
    ax_p1.set_title("paths (leader black)")
    ax_p2.set_title("paths, top view (x-y)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def plot_heatmap(ax, traj, axis: int = 0, component=None, log=False, cmap="viridis"):
    """The z-t heat map of the error field (the paper's 2-D view): |qt|(z^k, t) along mesh
    axis ``axis`` (on D >= 2 meshes the max over the other axes), or one ``component``.

    z^k = i^k / (r^k - 1) ([definition3]).  Returns the image for a colorbar.
    """
    from .pde import field

    f = field(traj)  # (T, r1, ..., rD, n)
    val = np.linalg.norm(f, axis=-1) if component is None else np.abs(f[..., component])
    other = tuple(k + 1 for k in range(f.ndim - 2) if k != axis)
    if other:
        val = val.max(axis=other)
    r = traj.shape[axis]
    t = np.asarray(traj.t)
    data = np.log10(np.maximum(val, 1e-16)) if log else val
    im = ax.imshow(
        data.T, aspect="auto", origin="lower", extent=(t[0], t[-1], 0.0, 1.0), cmap=cmap, interpolation="nearest"
    )
    ax.set_xlabel("t [h]")
    ax.set_ylabel(f"z^{axis + 1} (agent index / {r - 1})")
    return im
