"""Figures (matplotlib, written as PNG)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .chain import centerline_function  # noqa: E402
from .io import atomic_path  # noqa: E402

__all__ = ["plot_arm_shapes"]


def plot_arm_shapes(model, q, path, title=None):
    """Draw the arm at q (flexible) and with its modal coordinates zeroed (rigid), together."""
    f = centerline_function(model.chain)
    q = model.check_q(q)
    rigid = q.copy()
    rigid[model.flexible_index] = 0.0
    flex_pts = np.array(f(q))
    rigid_pts = np.array(f(rigid))
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*rigid_pts, "k--", lw=1.5, label="rigid (modal coordinates zero)")
    ax.plot(*flex_pts, "C0-", lw=2.5, label="flexible")
    tip = model.frame(q, "tip")
    ax.scatter(*tip[:3, 3], color="C3", s=30, label="tip frame")
    allp = np.hstack([flex_pts, rigid_pts])
    centre = allp.mean(axis=1)
    half = max(np.ptp(allp, axis=1).max() / 2, 0.1)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_xlabel("x0 [m]")
    ax.set_ylabel("y0 [m]")
    ax.set_zlabel("z0 [m]")
    ax.set_title(title or f"{model.name}: flexible and rigid shapes")
    ax.legend(loc="upper left", fontsize=8)
    text = ", ".join(f"{n}={v:.3g}" for n, v in zip(model.coordinates, q) if abs(v) > 0)
    fig.text(0.02, 0.02, "q: " + text, fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path
