"""Plotting helpers (matplotlib, NumPy inputs only). Used by the CLIs, experiments and notebooks."""

from __future__ import annotations

from typing import Dict, Optional

import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle


def new_figure(**kwargs):
    """A matplotlib Figure that draws off-screen, whatever pyplot's backend (inline in Jupyter,
    a window, or none): for writing files without touching the user's pyplot state."""
    return Figure(**kwargs)


def noise_field_grid(world, n: int = 201):
    """Noise rise (dB) of ``world`` on an n x n grid: (xs [n] m, ys [n] m, field [n, n] dB)."""
    h = world.half_extent
    xs = np.linspace(-h, h, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    field = np.asarray(world.noise_db(jnp.asarray(np.stack([gx, gy], -1))))
    return xs, xs, field


def plot_map(ax, world, *, geometries: Optional[Dict[str, np.ndarray]] = None,
             trajectories: Optional[Dict[str, np.ndarray]] = None, title: str = ""):
    """Draw the noise field, forbidden disc, emitter and station geometries on ``ax``.

    geometries: name -> [L, 2] m; trajectories: name -> [T, L, 2] m.
    """
    xs, ys, field = noise_field_grid(world)
    km = 1e-3
    im = ax.imshow(field, origin="lower", extent=[xs[0] * km, xs[-1] * km, ys[0] * km, ys[-1] * km],
                   cmap="Greens", vmin=0, vmax=max(20.0, float(field.max())))
    ax.contour(xs * km, ys * km, field, levels=[3.0], colors="green", linewidths=0.8)
    for h, em in enumerate(np.asarray(world.emitters) * km):  # every emitter and its forbidden disc
        ax.add_patch(Circle(em, world.forbidden_radius * km, color="grey", alpha=0.35, lw=0))
        ax.plot(*em, marker="*", color="k", ms=14, label="emitter" if world.n_emitters == 1 else None)
        if world.n_emitters > 1:
            ax.annotate(f"emitter {h + 1}", em, xytext=(6, 6), textcoords="offset points", fontsize=8)
    markers = "o^sDvP<>"
    for i, (name, st) in enumerate((trajectories or {}).items()):
        st = np.asarray(st) * km
        for l in range(st.shape[1]):
            ax.plot(st[:, l, 0], st[:, l, 1], "-", lw=1, color=f"C{i}", alpha=0.7)
        ax.plot(st[-1, :, 0], st[-1, :, 1], markers[i % 8], color=f"C{i}", ms=8, label=name)
    for i, (name, st) in enumerate((geometries or {}).items()):
        st = np.asarray(st) * km
        j = i + len(trajectories or {})
        ax.plot(st[:, 0], st[:, 1], markers[j % 8], color=f"C{j}", ms=9, mfc="none", mew=2, label=name)
    ax.set_xlabel("x (km)")
    ax.set_ylabel("y (km)")
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=7)
    return im


def save_map(path, world, **kwargs):
    """Save :func:`plot_map` to ``path`` (PNG)."""
    fig = new_figure(figsize=(7, 6))
    ax = fig.subplots()
    im = plot_map(ax, world, **kwargs)
    fig.colorbar(im, ax=ax, label="noise rise (dB)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_learning_curve(path, rows, title: str):
    """Training curves of a run's metrics rows (``metrics.jsonl``): episode return of the
    training rollouts, their final-step bound, and the IB loss, per update. Saved as PNG."""
    ret = np.concatenate([r["episode_return"] for r in rows])
    fb = np.concatenate([r["final_bound"] for r in rows])
    ib = np.concatenate([r["ib_loss"] for r in rows])
    x = np.arange(1, len(ret) + 1)
    fig = new_figure(figsize=(7, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot(x, ret)
    axes[0].set_ylabel("episode return\n(training rollouts)")
    axes[1].plot(x, fb)
    axes[1].set_yscale("log")
    axes[1].set_ylabel("final bound (m)\n(training rollouts)")
    axes[2].plot(x, ib)
    axes[2].set_ylabel("IB loss")
    axes[2].set_xlabel("update")
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
