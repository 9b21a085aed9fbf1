"""Matplotlib figures (nothing numeric imports this module)."""

from __future__ import annotations

import os

import numpy as np

__all__ = [
    "paper_figure",
    "plot_errors",
    "plot_paths",
    "plot_top_view",
    "plot_heatmap",
    "animate",
    "check_animation_path",
    "pyplot",
]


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


def plot_top_view(ax, traj, axes=(0, 1)):
    """Paths of every agent projected on two Hill-frame axes, on plain 2-D axes (default x-y,
    the orbital plane seen from above; km).  The leader is black, the initial positions grey."""
    q = np.asarray(traj.q)
    leaders = np.asarray(traj.leaders)
    a, b = axes
    names = ("x", "y", "z")
    for i in range(q.shape[1]):
        kw = dict(color="k", lw=1.6, zorder=3) if leaders[i] else dict(lw=0.8)
        ax.plot(q[:, i, a], q[:, i, b], **kw)
    ax.scatter(q[0, :, a], q[0, :, b], marker="o", s=8, color="0.4", zorder=4)
    ax.set_xlabel(f"{names[a] if a < 3 else 'q%d' % a} [km]")
    ax.set_ylabel(f"{names[b] if b < 3 else 'q%d' % b} [km]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def paper_figure(traj, path=None, title=None):
    """Errors and controls of followers 1 and 2, the 3-D paths and the top view (x-y)."""
    plt = pyplot()
    fig = plt.figure(figsize=(13, 8.5))
    ax_e = fig.add_subplot(2, 2, 1)
    ax_u = fig.add_subplot(2, 2, 2)
    plot_errors(ax_e, ax_u, traj)
    ax_p1 = fig.add_subplot(2, 2, 3, projection="3d")
    ax_p2 = fig.add_subplot(2, 2, 4)
    plot_paths(ax_p1, traj)
    plot_top_view(ax_p2, traj)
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


def check_animation_path(path, name: str = "`path`") -> str:
    """The extension of an animation file, ``".gif"`` (Pillow) or ``".mp4"`` (only where ffmpeg is
    installed); anything else is a ValueError naming ``name``."""
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"{name} must end in .gif or .mp4, got {str(path)!r}")
    if ext == ".mp4":
        import matplotlib.animation

        if not matplotlib.animation.writers.is_available("ffmpeg"):
            raise ValueError(f"{name} {str(path)!r} is an MP4, which needs ffmpeg on the PATH; write a .gif instead")
    return ext


def animate(traj, path, axes=(0, 1), frames: int = 120, fps: int = 20, trail: int = 15, dpi: int = 90):
    """Write an animation of a formation to ``path`` (``.gif`` with Pillow, ``.mp4`` with ffmpeg).

    Each frame shows, on two Hill-frame axes (default x-y, km), every agent as a dot coloured by
    its position error |q_i - q_i^ref| (km, log colour scale), every agent's reference
    q_i^ref(t) as a small cross, the leader's path so far as a black line, and a short trail
    of each agent's last ``trail`` frames (formations of up to 256 agents).  ``frames`` save
    points are taken evenly from the trajectory (all of them when it has fewer).  Returns
    ``path``.
    """
    import matplotlib.animation as manimation
    from matplotlib.colors import LogNorm

    ext = check_animation_path(path)
    if not (isinstance(frames, int) and frames >= 2):
        raise ValueError(f"`frames` must be an int >= 2, got {frames!r}")
    if not (isinstance(fps, int) and fps >= 1):
        raise ValueError(f"`fps` must be an int >= 1, got {fps!r}")
    q = np.asarray(traj.q)
    q_ref = np.asarray(traj.q_ref)
    t = np.asarray(traj.t)
    leaders = np.asarray(traj.leaders)
    a, b = axes
    idx = np.unique(np.linspace(0, t.size - 1, min(frames, t.size)).round().astype(int))
    err = np.linalg.norm(q - q_ref, axis=-1)  # (T, N)
    lo = max(float(err[idx].min()), 1e-6 * max(float(err[idx].max()), 1e-12))
    norm = LogNorm(vmin=lo, vmax=max(float(err[idx].max()), lo * 10))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    names = ("x", "y", "z")
    pad = 0.05 * (np.ptp(q[..., [a, b]]) + 1e-9)
    ax.set_xlim(min(q[..., a].min(), q_ref[..., a].min()) - pad, max(q[..., a].max(), q_ref[..., a].max()) + pad)
    ax.set_ylim(min(q[..., b].min(), q_ref[..., b].min()) - pad, max(q[..., b].max(), q_ref[..., b].max()) + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"{names[a] if a < 3 else 'q%d' % a} [km]")
    ax.set_ylabel(f"{names[b] if b < 3 else 'q%d' % b} [km]")
    ax.grid(alpha=0.3)
    refs = ax.scatter(q_ref[0, :, a], q_ref[0, :, b], marker="+", s=30, color="0.5", lw=0.8, label="references")
    (lead_path,) = ax.plot([], [], color="k", lw=1.4, label="leader's path")
    # One line per agent: kept for small formations only (a large one is a cloud of dots).
    n_trails = q.shape[1] if q.shape[1] <= 256 and trail > 0 else 0
    trails = ax.plot(np.zeros((2, n_trails)), np.zeros((2, n_trails)), color="C0", lw=0.5, alpha=0.4)
    dots = ax.scatter(q[0, :, a], q[0, :, b], c=err[0], cmap="plasma", norm=norm, s=18, zorder=3, label="agents")
    fig.colorbar(dots, ax=ax, label="|q - q_ref| [km]")
    ax.legend(loc="upper right", fontsize=7)
    title = ax.set_title("")
    lead = np.flatnonzero(leaders)

    def draw(k):
        j = idx[k]
        dots.set_offsets(q[j][:, [a, b]])
        dots.set_array(err[j])
        refs.set_offsets(q_ref[j][:, [a, b]])
        if lead.size:
            lead_path.set_data(q[: j + 1, lead[0], a], q[: j + 1, lead[0], b])
        start = idx[max(k - trail, 0)]
        for i, line in enumerate(trails):
            line.set_data(q[start : j + 1, i, a], q[start : j + 1, i, b])
        title.set_text(f"t = {t[j]:.2f} h, max error {err[j].max():.3g} km")
        return (dots, refs, lead_path, title, *trails)

    anim = manimation.FuncAnimation(fig, draw, frames=idx.size, blit=False)
    writer = manimation.PillowWriter(fps=fps) if ext == ".gif" else manimation.FFMpegWriter(fps=fps)
    try:
        anim.save(str(path), writer=writer, dpi=dpi)
    finally:
        plt.close(fig)
    return path
