"""Figures (matplotlib, written as PNG)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .chain import centerline_function  # noqa: E402
from .io import atomic_path  # noqa: E402

__all__ = ["plot_arm_shapes", "plot_tip_histories", "plot_residuals",
           "plot_joints_and_inputs", "animate_arm", "plot_sweep"]


def _polylines(model, q):
    """{link name: 3 x K points} of the arm at q."""
    f = model.chain.__dict__.get("_centerline")
    if f is None:
        f = model.chain.__dict__["_centerline"] = centerline_function(model.chain)
    out = f(q=q)
    return {name: np.array(out[name]) for name in f.name_out()}


def _cube_axes(ax, points):
    """Equal axes (a cube) around 3 x K points in {0}, labelled."""
    centre = points.mean(axis=1)
    half = max(np.ptp(points, axis=1).max() / 2, 0.1)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_xlabel("x0 [m]")
    ax.set_ylabel("y0 [m]")
    ax.set_zlabel("z0 [m]")


def plot_arm_shapes(model, q, path, title=None):
    """Draw the arm at q (flexible) and with its modal coordinates zeroed (rigid), together."""
    q = model.check_q(q)
    rigid = q.copy()
    rigid[model.flexible_index] = 0.0
    flex_lines, rigid_lines = _polylines(model, q), _polylines(model, rigid)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for k, (name, pts) in enumerate(flex_lines.items()):
        lw = 5.0 if not model.chain.links[k].flexible else 2.5
        ax.plot(*rigid_lines[name], "k--", lw=1.0, label="rigid (modal coordinates zero)" if k == 0 else None)
        ax.plot(*pts, f"C{k}-", lw=lw, alpha=0.85, label=name)
    frames = model.frames(q)
    for k, body in enumerate(model.chain.bodies):  # the bodies, named as in the model file
        link = model.chain.links[body.link]
        if body.at == "tip":
            T = frames[f"{body.link + 1}e"]
        elif link.flexible and len(link.segments) > 1 and link.segments[1].flexible:
            T = model.station(q, body.link + 1, 1.0, part="inside")
        else:
            T = frames[str(body.link + 1)].copy()
            T = T @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, q[body.link] - link.length],
                              [0, 0, 0, 1.0]])
        offset = np.array(model.parameters[body.name]["offset_m"])
        ax.scatter(*(T[:3, :3] @ offset + T[:3, 3]), marker="o", s=40, color=f"C{(k + 5) % 10}",
                   label=f"{body.name} ({model.parameters[body.name]['mass_kg']:g} kg)")
    _cube_axes(ax, np.hstack(list(flex_lines.values()) + list(rigid_lines.values())))
    ax.set_title(title or f"{model.name}: flexible and rigid shapes")
    ax.legend(loc="upper left", fontsize=8)
    text = ", ".join(f"{n}={v:.3g}" for n, v in zip(model.coordinates, q) if abs(v) > 0)
    fig.text(0.02, 0.02, "q: " + text, fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


_TIP_LABELS = {
    "v": ("in-plane v3 at the end effector", "mm", 1e3),
    "u": ("out-of-plane u3 at the end effector", "mm", 1e3),
    "phi": ("torsion phi at the end effector", "mrad", 1e3),
}  # the paper's arm's names (plot_sweep's panels)


def _tip_panels(results, fields):
    """The panels of a tip figure: ``fields`` as :meth:`flexarm.Model.tip_fields` gives them,
    or, when None, every tip field that is not identically zero in some result (a field the
    model lacks is exactly zero), labelled by its key alone."""
    if fields is not None:
        return [(f["key"], f["label"], f.get("unit", "mm"), f.get("scale", 1e3),
                 f.get("short", f["key"])) for f in fields]
    panels = []
    first = next(iter(results.values()))
    for key in ("v", "u", "phi"):
        if key not in first.tip:
            continue
        if any(np.any(np.asarray(r.tip[key]) != 0) for r in results.values()):
            unit = "mrad" if key == "phi" else "mm"
            panels.append((key, f"tip {key}", unit, 1e3, f"tip {key}"))
    return panels or [("u", "tip u (no tip deformation)", "mm", 1e3, "tip u")]


def _mark(axes, t):
    if t is not None:
        for ax in np.ravel(axes):
            ax.axvline(t, color="k", lw=0.8, ls=":")


def _finish_time_plot(fig, axes, path, title, mark_time, legend_loc):
    axes[0].legend(fontsize=8, loc=legend_loc)
    axes[-1].set_xlabel("t [s]")
    _mark(axes, mark_time)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    return path


def plot_tip_histories(results, path, title="Tip deformation", mark_time=None, fields=None):
    """Tip deformations against time (the paper's Figs. 7-12), the cases overlaid on equal
    axes, one panel per field the model has.

    Parameters
    ----------
    results : dict
        Legend label -> SimulationResult (or anything with ``t`` and ``tip``).
    path : str or Path
        The PNG to write.
    title : str
    mark_time : float, optional
        Draws a dotted line there (e.g. the end of a manoeuvre).
    fields : list of dict, optional
        The panels and their labels, ``model.tip_fields()``; by default the non-zero fields,
        labelled by their keys.

    Returns
    -------
    path
    """
    panels = _tip_panels(results, fields)
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.7 * len(panels) + 0.5), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    for ax, (key, label, unit, scale, short) in zip(axes, panels):
        for i, (name, res) in enumerate(results.items()):
            ax.plot(res.t, scale * np.asarray(res.tip[key]), color=f"C{i}", lw=1.0, label=name)
        ax.set_ylabel(f"{short} [{unit}]")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    return _finish_time_plot(fig, axes, path, title, mark_time, "upper right")


def plot_residuals(results, static, path, T, title="Distance from the static equilibrium",
                   fields=None):
    """|tip - tip at the static equilibrium| against time on a log scale, the cases overlaid:
    the residual vibration after T that a linear plot cannot show.

    Parameters
    ----------
    results : dict
        Legend label -> result with ``t`` and ``tip``.
    static : dict
        The tip deformations at the static equilibrium, by key.
    path : str or Path
    T : float
        The end of the manoeuvre (marked).
    title : str
    fields : list of dict, optional
        As for :func:`plot_tip_histories`.

    Returns
    -------
    path
    """
    panels = _tip_panels(results, fields)
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.7 * len(panels) + 0.5), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    for ax, (key, label, unit, scale, short) in zip(axes, panels):
        for i, (name, res) in enumerate(results.items()):
            dist = np.abs(np.asarray(res.tip[key]) - static[key])
            ax.semilogy(res.t, np.maximum(scale * dist, 1e-12), color=f"C{i}", lw=0.8, label=name)
        ax.set_ylabel(f"|{key} - static| [{unit}]")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3, which="both")
    return _finish_time_plot(fig, axes, path, title, T, "lower left")


def plot_joints_and_inputs(results, path, joint_names=None, mark_time=None, prismatic=None):
    """Joint trajectories and inputs of each case.

    Parameters
    ----------
    results : dict
        Legend label -> result with ``t``, ``q``, ``tau`` and, unless the next two are given,
        ``coordinates`` and ``metadata["prismatic"]``.
    path : str or Path
    joint_names : list of str, optional
        The joints' names (default: the results' first coordinates).
    mark_time : float, optional
        As for :func:`plot_tip_histories`.
    prismatic : list of str, optional
        Names of the prismatic joints (drawn in m, their inputs in N; the others in deg, N m).

    Returns
    -------
    path
    """
    first = next(iter(results.values()))
    nj = first.tau.shape[1]
    names = list(joint_names) if joint_names is not None else list(first.coordinates[:nj])
    names += [f"joint {j + 1}" for j in range(len(names), nj)]
    prismatic = set(prismatic if prismatic is not None
                    else getattr(first, "metadata", {}).get("prismatic", []))
    fig, axes = plt.subplots(nj, 2, figsize=(10, 2.6 * nj), sharex=True, squeeze=False)
    for i, (name, res) in enumerate(results.items()):
        for j in range(nj):
            jn = names[j]
            is_angle = jn not in prismatic
            scale, unit = (180 / np.pi, "deg") if is_angle else (1.0, "m")
            axes[j, 0].plot(res.t, scale * res.q[:, j], color=f"C{i}", lw=1.0, label=name)
            axes[j, 0].set_ylabel(f"{jn} [{unit}]")
            axes[j, 1].plot(res.t, res.tau[:, j], color=f"C{i}", lw=1.0, label=name)
            axes[j, 1].set_ylabel(f"{'torque' if is_angle else 'force'} on {jn} "
                                  f"[{'N m' if is_angle else 'N'}]")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title("joint trajectories", fontsize=9)
    axes[0, 1].set_title("inputs", fontsize=9)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    _mark(axes, mark_time)
    fig.tight_layout()
    _save(fig, path)
    return path


def animate_arm(model, result, path, frames=60, magnify=None, fps=15):
    """GIF of the arm during a manoeuvre, the deformation magnified (and said so)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    fi = model.flexible_index
    peak = max(np.max(np.abs(result.q[:, fi])) if fi else 0.0, 1e-12)
    if magnify is None:
        magnify = float(10 ** np.floor(np.log10(0.05 / peak))) if peak < 0.05 else 1.0
    idx = np.linspace(0, result.t.size - 1, frames).astype(int)
    pts = []
    for k in idx:
        q = result.q[k].copy()
        q[fi] *= magnify
        pts.append(np.hstack(list(_polylines(model, q).values())))
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(projection="3d")
    (line,) = ax.plot([], [], [], "C0-", lw=2.5)
    (ghost,) = ax.plot(*pts[-1], "k--", lw=0.8, alpha=0.5, label="final")
    text = ax.text2D(0.02, 0.95, "", transform=ax.transAxes, fontsize=9)
    _cube_axes(ax, np.hstack(pts))
    ax.set_title(f"{model.name}: deformation x{magnify:g}", fontsize=10)

    def draw(i):
        line.set_data(pts[i][0], pts[i][1])
        line.set_3d_properties(pts[i][2])
        text.set_text(f"t = {result.t[idx[i]]:.2f} s   (deformation magnified x{magnify:g})")
        return line, text

    anim = FuncAnimation(fig, draw, frames=len(pts), blit=False)
    with atomic_path(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def _save(fig, path):
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def plot_sweep(rows, cases, out, cases_dir, overlay=4):
    """Plots of a sweep: the summary quantities against a 1-D sweep's value, heat maps of the
    final torsion and transverse deflection over a 2-D grid, and tip histories of some cases."""
    from pathlib import Path

    from .simulate import SimulationResult
    from .sweep import _columns, _flat

    out = Path(out)
    cols = _columns(cases)
    flats = [_flat(c) for c in cases]
    varying = [c for c in cols if len({json_key(f.get(c)) for f in flats}) > 1
               and all(isinstance(f.get(c), (int, float)) for f in flats)]
    ok = [i for i, r in enumerate(rows) if r.get("status") == "ok"]
    paths = []
    if len(varying) == 1 and ok:
        key = varying[0]
        x = np.array([flats[i][key] for i in ok])
        order = np.argsort(x)
        fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
        for ax, kind in zip(axes, ("peak", "rms", "final")):
            for f, (label, unit, scale) in _TIP_LABELS.items():
                y = np.array([rows[i][f"{kind}_tip_{f}"] for i in ok]) * scale
                ax.plot(x[order], y[order], "o-", label=f"{f} [{unit}]")
            ax.set_ylabel(f"{kind} tip")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[-1].set_xlabel(key)
        fig.suptitle(f"sweep over {key}")
        fig.tight_layout()
        _save(fig, out / "sweep_1d.png")
        paths.append(out / "sweep_1d.png")
    if len(varying) == 2 and ok:
        kx, ky = varying
        xs = sorted({flats[i][kx] for i in ok})
        ys = sorted({flats[i][ky] for i in ok})
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
        for ax, (field, label, scale) in zip(axes, (("final_tip_phi", "final torsion phi [mrad]", 1e3),
                                                    ("final_tip_v", "final in-plane v [mm]", 1e3))):
            Z = np.full((len(ys), len(xs)), np.nan)
            for i in ok:
                Z[ys.index(flats[i][ky]), xs.index(flats[i][kx])] = rows[i][field] * scale
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="coolwarm",
                           extent=[min(xs), max(xs), min(ys), max(ys)] if len(xs) > 1 and len(ys) > 1 else None)
            fig.colorbar(im, ax=ax, label=label)
            ax.set_xlabel(kx)
            ax.set_ylabel(ky)
            ax.set_title(label, fontsize=9)
        fig.tight_layout()
        _save(fig, out / "sweep_heatmaps.png")
        paths.append(out / "sweep_heatmaps.png")
    if ok:
        finals = np.array([rows[i]["final_tip_phi"] for i in ok])
        pick = sorted({ok[int(np.argmin(finals))], ok[int(np.argmax(finals))], ok[0], ok[-1]})[:overlay]
        results = {}
        for i in pick:
            path = Path(cases_dir) / f"{rows[i]['case_id']}.npz"
            if path.exists():
                label = ", ".join(f"{k}={_short(v)}" for k, v in cases[i].items())
                results[label] = SimulationResult.load(path)
        if results:
            plot_tip_histories(results, out / "sweep_overlay.png", title="Tip histories of selected cases")
            paths.append(out / "sweep_overlay.png")
    return paths


def json_key(v):
    import json

    return json.dumps(v, sort_keys=True)


def _short(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ",".join(_short(x) for x in v) + "]"
    return str(v)
