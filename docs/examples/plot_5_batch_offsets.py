"""
Batch-comparing payload offsets, locally and on a Dask cluster
==============================================================

:func:`flexarm.sweep` runs one manoeuvre over many *cases*, each a set of model overrides
(here the payload's mass-centre offset), in parallel: local processes by default, or the
workers of a ``dask.distributed`` cluster. Every case is written to its own file as it
finishes; ``summary.csv`` has one row per case with units in its column names. A sweep is
resumable: run it again and the finished cases are verified (SHA-256) and reused, unless
anything that produced them (their *recipe*: the model and controller files, tf, dt, the
integrator and its tolerances, the version) changed. ``flexarm sweep --grid ...`` is the
command line (:ref:`cli-sweep`).
"""

# %%
# The cases
# ---------
# :func:`flexarm.grid_cases` makes the Cartesian product of a grid of override values
# (:func:`flexarm.cases_from_csv` reads them from a table instead). A 3-vector's component
# is its key plus ``.x``, ``.y`` or ``.z``.
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import flexarm

cases = flexarm.grid_cases({"payload.offset.x": [-0.0707, 0.0, 0.0707],
                            "payload.offset.y": [-0.0707, 0.0]})
print(len(cases), "cases:", cases[:2], "...")
out = Path(tempfile.mkdtemp()) / "offsets"

# %%
# Locally
# -------
# Two worker processes (the default is one per core), a 2-s manoeuvre of the paper's LQI.
t0 = time.perf_counter()
rows = flexarm.sweep("spherical_rrp", "lqi_paper", cases, out, workers=2, tf=2.0,
                     progress=False, plots=False)
print(f"{len(rows)} cases in {time.perf_counter() - t0:.1f} s:",
      sorted({r["status"] for r in rows}))
print(sorted(p.name for p in out.iterdir()))
print([k for k in rows[0] if k.startswith(("peak_tip", "settling"))])

# %%
# A second run of the same sweep recomputes nothing: every case file is checked against its
# digest and reused.
t0 = time.perf_counter()
again = flexarm.sweep("spherical_rrp", "lqi_paper", cases, out, workers=2, tf=2.0,
                      progress=False, plots=False)
print(f"again: {time.perf_counter() - t0:.1f} s")

# %%
# The peak tip twist over the grid: next to nothing with the payload centred, and tens of
# milliradians with it offset, by an amount that depends on the offset's direction as well
# as its size.
for case, row in zip(cases, rows):
    print(case, f"peak twist {1e3 * row['peak_tip_phi_rad']:.2f} mrad")
xs = sorted({c["payload.offset.x"] for c in cases})
ys = sorted({c["payload.offset.y"] for c in cases})
peak = np.full((len(ys), len(xs)), np.nan)
for case, row in zip(cases, rows):
    peak[ys.index(case["payload.offset.y"]), xs.index(case["payload.offset.x"])] = \
        row["peak_tip_phi_rad"]
fig, ax = plt.subplots(figsize=(5.5, 3.5), layout="constrained")
image = ax.imshow(1e3 * peak, origin="lower", cmap="viridis", aspect="auto",
                  extent=[xs[0] - 0.035, xs[-1] + 0.035, ys[0] - 0.035, ys[-1] + 0.035])
fig.colorbar(image, label="peak tip twist [mrad]")
ax.set_xticks(xs)
ax.set_yticks(ys)
ax.set_xlabel("payload.offset.x [m]")
ax.set_ylabel("payload.offset.y [m]")

# %%
# On a Dask cluster
# -----------------
# The same sweep on the workers of a ``dask.distributed`` cluster, given by its scheduler's
# address. Here a ``LocalCluster`` of two workers in this process (``processes=False``, so
# that the example runs the same as a script, in a notebook and in this site's build); on
# a real cluster the address is the scheduler's (``flexarm sweep --dask-scheduler
# tcp://host:8786``), and ``flexarm sweep --dask-local 2`` starts a local cluster of worker
# processes. Each worker builds the model once (the compiled equations come from the cache)
# and runs the cases it is given. A new output folder, so that every case runs again.
from dask.distributed import LocalCluster  # noqa: E402

with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                  dashboard_address=":0") as cluster:
    t0 = time.perf_counter()
    dask_rows = flexarm.sweep("spherical_rrp", "lqi_paper", cases, out.with_name("dask"),
                              executor="dask", scheduler=cluster.scheduler_address, tf=2.0,
                              progress=False, plots=False)
    print(f"Dask: {len(dask_rows)} cases in {time.perf_counter() - t0:.1f} s")

# the same numbers, wherever they ran
print("largest difference in peak twist:",
      max(abs(a["peak_tip_phi_rad"] - b["peak_tip_phi_rad"]) for a, b in zip(rows, dask_rows)))
