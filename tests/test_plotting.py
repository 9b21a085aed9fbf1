"""Figures and animations, on a small hand-made trajectory (no solve, so no compile)."""

import types

import numpy as np
import pytest
from PIL import Image

from formation_jax import plotting


def _traj(T=30, N=4):
    t = np.linspace(0.0, 6.0, T)
    q_ref = np.zeros((T, N, 3))
    q_ref[..., 0] = np.cos(t)[:, None] + 10.0 * np.arange(N)[None, :]
    q_ref[..., 1] = np.sin(t)[:, None]
    q = q_ref + np.exp(-t)[:, None, None] * np.linspace(0.5, 1.0, N)[None, :, None]
    leaders = np.zeros(N, bool)
    leaders[0] = True
    return types.SimpleNamespace(t=t, q=q, q_ref=q_ref, q_err=q - q_ref, u=np.zeros_like(q), leaders=leaders)


def test_paper_figure_top_view_is_two_dimensional(tmp_path):
    fig = plotting.paper_figure(_traj())
    names = [ax.name for ax in fig.axes]
    assert names == ["rectilinear", "rectilinear", "3d", "rectilinear"]
    top = fig.axes[3]
    assert top.get_xlabel() == "x [km]" and top.get_ylabel() == "y [km]"
    assert len(top.lines) == 4  # one path per agent
    np.testing.assert_allclose(top.lines[0].get_xdata(), _traj().q[:, 0, 0])


def test_animate_gif_frames_and_errors(tmp_path):
    traj = _traj()
    path = tmp_path / "f.gif"
    assert plotting.animate(traj, path, frames=5, fps=5) == path
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 5
        first = np.asarray(im.convert("RGB"))
        im.seek(4)
        last = np.asarray(im.convert("RGB"))
    assert first.shape == last.shape and np.any(first != last)  # the agents moved
    with pytest.raises(ValueError, match="`path` must end in .gif or .mp4"):
        plotting.animate(traj, tmp_path / "f.avi")
    with pytest.raises(ValueError, match="`frames` must be an int >= 2"):
        plotting.animate(traj, path, frames=1)
    assert not (tmp_path / "f.avi").exists()


def test_animate_mp4_needs_ffmpeg(tmp_path, monkeypatch):
    import matplotlib.animation as manimation

    monkeypatch.setattr(manimation.writers, "is_available", lambda name: False)
    with pytest.raises(ValueError, match="needs ffmpeg"):
        plotting.animate(_traj(), tmp_path / "f.mp4", frames=3)
    assert not (tmp_path / "f.mp4").exists()
