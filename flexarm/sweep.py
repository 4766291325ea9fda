"""Batch comparison of PTP runs that differ in a few parameters (payload offset, mass, ...).

Each case is a dict of model overrides (dotted keys, as for ``load_model``). Every finished
case is written at once, atomically, to ``out/cases/<id>.npz`` (the simulate result format;
``<id>.json`` holds its summary row), ``<id>`` a stable hash of its overrides, so a re-run skips
what is on disk and an interrupted sweep loses nothing. ``out/summary.csv`` is rewritten
atomically at the end. Cases run on a local process pool by default, or on a Dask cluster.
"""

import csv
import hashlib
import io
import itertools
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from .errors import FlexarmError, SweepError
from .io import atomic_path, ensure_dir, write_text_atomic
from .spec import parse_value

__all__ = ["sweep", "grid_cases", "parse_grid", "cases_from_csv", "case_id", "SweepError",
           "SUMMARY_METRICS"]

SUMMARY_METRICS = ["status", "peak_tip_u", "peak_tip_v", "peak_tip_phi", "rms_tip_u",
                   "rms_tip_v", "rms_tip_phi", "final_tip_u", "final_tip_v", "final_tip_phi",
                   "settling_phi_s", "wall_s", "message"]


# ---------------------------------------------------------------- cases
def case_id(overrides):
    """Stable 16-hex id of a case: the hash of its overrides in canonical JSON."""
    text = json.dumps(_plain(overrides), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


def parse_grid(spec):
    """Parse one grid option ``KEY=VALUES``.

    VALUES is a TOML list (``[-0.0707, 0]``, ``[[0, 0, 0], [0.1, 0, 0]]``) or an inclusive
    range ``START:STOP:COUNT`` (``-0.1:0.1:5`` gives 5 evenly spaced values). Returns
    (key, list of values).
    """
    key, sep, text = spec.partition("=")
    key, text = key.strip(), text.strip()
    if not sep or not key or not text:
        raise SweepError(f"a grid takes KEY=VALUES (a TOML list or START:STOP:COUNT), got {spec!r}.")
    if text.startswith("["):
        values = parse_value(text)
        if not isinstance(values, list) or not values:
            raise SweepError(f"the grid of {key} is not a non-empty TOML list: {text!r}.")
        return key, values
    parts = text.split(":")
    if len(parts) != 3:
        raise SweepError(f"the grid of {key} must be a TOML list or START:STOP:COUNT, got {text!r}.")
    try:
        start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise SweepError(f"the grid of {key} must be START:STOP:COUNT with numbers, got {text!r}.") from None
    if count < 1 or not (math.isfinite(start) and math.isfinite(stop)):
        raise SweepError(f"the grid of {key} needs finite bounds and COUNT >= 1, got {text!r}.")
    return key, [float(v) for v in np.linspace(start, stop, count)]


def grid_cases(grid):
    """Cases of the Cartesian product of a grid {key: [values...]} (keys in the given order)."""
    if not grid:
        raise SweepError("the grid is empty.")
    keys = list(grid)
    for k in keys:
        if not isinstance(grid[k], (list, tuple)) or len(grid[k]) == 0:
            raise SweepError(f"the grid of {k} has no values.")
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def cases_from_csv(path):
    """Cases from a CSV file with one column per override key and one row per case
    (cells parsed as TOML values, so ``[0.1, 0, 0]`` is a list)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SweepError(f"cannot read the cases file {path} ({exc.strerror}).") from None
    reader = csv.reader(io.StringIO(text))
    rows = [r for r in reader if r and any(c.strip() for c in r)]
    if len(rows) < 2:
        raise SweepError(f"{path}: needs a header row of keys and at least one case.")
    header = [h.strip() for h in rows[0]]
    if any(not h for h in header) or len(set(header)) != len(header):
        raise SweepError(f"{path}: the header has an empty or repeated column name.")
    cases = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise SweepError(f"{path}: row {n} has {len(row)} cells, the header {len(header)} "
                             "(a missing column).")
        cells = [c.strip() for c in row]
        if any(c == "" for c in cells):
            raise SweepError(f"{path}: row {n} has an empty cell (a missing value).")
        cases.append({k: parse_value(c) for k, c in zip(header, cells)})
    return cases


def _columns(cases):
    """Summary columns of the overrides: 3-vectors expand to key.x, key.y, key.z."""
    cols = []
    for case in cases:
        for k, v in case.items():
            names = [f"{k}.{c}" for c in "xyz"] if isinstance(v, list) and len(v) == 3 else [k]
            for name in names:
                if name not in cols:
                    cols.append(name)
    return cols


def _flat(case):
    out = {}
    for k, v in case.items():
        if isinstance(v, list) and len(v) == 3:
            out.update({f"{k}.{c}": v[i] for i, c in enumerate("xyz")})
        else:
            out[k] = v
    return out


# ---------------------------------------------------------------- one case (in a worker)
_WORKERS = {}  # per process: (model, controller, tf) -> (base model, controller spec)


def settling_time(t, phi, fraction=0.02):
    """First time after which |phi - phi_final| stays within ``fraction`` of max |phi|."""
    if t.size == 0:
        return float("nan")
    band = fraction * np.max(np.abs(phi))
    outside = np.nonzero(np.abs(phi - phi[-1]) > band)[0]
    return float(t[0] if outside.size == 0 else t[min(outside[-1] + 1, t.size - 1)])


def _summary_row(res, wall):
    s = res.summary()
    row = {"status": res.status, "message": res.message, "wall_s": wall}
    for kind in ("peak", "rms", "final"):
        for f in ("u", "v", "phi"):
            row[f"{kind}_tip_{f}"] = s[f"{kind}_tip"][f]
    row["settling_phi_s"] = settling_time(res.t, res.tip["phi"])
    return row


def _prepare(model_spec, controller_spec):
    """Build (once per process) the base model, its derived equations, the rigid design model
    and the compiled ODE; every case with the same structure reuses them."""
    from .linearize import reduced_dynamics
    from .controller_files import load_controller
    from .model import load_model
    from .simulate import _fast_functions

    key = (str(model_spec), str(controller_spec))
    if key not in _WORKERS:
        base, spec = load_model(model_spec), load_controller(controller_spec)
        reduced_dynamics(base, spec.get("rigid", False))
        _fast_functions(base, "cvodes")
        _WORKERS[key] = (base, spec)
    return _WORKERS[key]


def run_case(model_spec, controller_spec, tf, overrides, cases_dir):
    """Run one case and write its files; returns its summary row. Never raises for a bad
    case: its status says what went wrong."""
    from .ptp import simulate_task

    cid = case_id(overrides)
    start = time.perf_counter()
    try:
        base, spec = _prepare(model_spec, controller_spec)
        model = base.with_overrides(overrides)
        _, res = simulate_task(model, spec, tf)
        res.metadata.update(case_id=cid, case_overrides=_plain(overrides))
        res.save(Path(cases_dir) / f"{cid}.npz")
        row = _summary_row(res, res.wall_s)
    except FlexarmError as exc:
        row = {m: float("nan") for m in SUMMARY_METRICS}
        row.update(status="bad_parameters", message=str(exc),
                   wall_s=time.perf_counter() - start)
    row = {"case_id": cid, "overrides": _plain(overrides), **row}
    write_text_atomic(Path(cases_dir) / f"{cid}.json", json.dumps(row, allow_nan=True))
    return row


def _done(cases_dir, cid):
    path = Path(cases_dir) / f"{cid}.json"
    if not path.exists():
        return None
    try:
        row = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if row.get("status") in ("ok", "stroke_limit", "integrator_failure") and \
            not (Path(cases_dir) / f"{cid}.npz").exists():
        return None
    return row


# ---------------------------------------------------------------- the sweep
def sweep(model, controller, cases, out, workers=None, executor="process", scheduler=None,
          tf=None, progress=True, dask_local=None, plots=True):
    """Run PTP cases and compare them.

    Parameters
    ----------
    model, controller : str or Path
        Model and controller specs (TOML paths or bundled names).
    cases : list of dict
        Override dicts, one per case.
    out : str or Path
        Output folder: ``cases/``, ``summary.csv`` and plots.
    workers : int, optional
        Local processes (default: the number of cores).
    executor : {"process", "dask"}
    scheduler : str, optional
        Address of a running ``dask.distributed`` scheduler (with ``executor="dask"``).
    dask_local : int, optional
        Start a local Dask cluster of this many workers for the run instead.
    tf : float, optional
        Final time (default: the controller file's).
    progress : bool
        Show a tqdm bar.
    plots : bool
        Write the comparison plots at the end.

    Returns
    -------
    list of dict
        The summary rows in case order.
    """
    if not cases:
        raise SweepError("there are no cases to run.")
    if executor not in ("process", "dask"):
        raise SweepError(f"executor must be 'process' or 'dask', not {executor!r}.")
    # validate every case before anything runs: a bad key stops the sweep, a bad value is a case
    from .errors import OverrideError
    from .controller_files import load_controller
    from .spec import apply_overrides, read_model_file

    base_raw = read_model_file(model)[0]
    load_controller(controller)
    for case in cases:
        if not isinstance(case, dict) or not case:
            raise SweepError(f"a case must be a non-empty dict of overrides, got {case!r}.")
        try:
            apply_overrides(base_raw, case)  # the keys' check of load_model, before anything runs
        except OverrideError as exc:
            raise SweepError(f"in the cases: {exc}") from None
    out = ensure_dir(out)
    cases_dir = ensure_dir(out / "cases")
    _clean_stale(cases_dir)
    ids = [case_id(c) for c in cases]
    rows = {cid: _done(cases_dir, cid) for cid in ids}
    todo = [(cid, c) for cid, c in zip(ids, cases) if rows[cid] is None]
    todo = list({cid: (cid, c) for cid, c in todo}.values())  # a repeated case runs once
    bar = _bar(len(ids), len(ids) - len(todo), progress)
    failures = sum(1 for r in rows.values() if r and r.get("status") != "ok")
    interrupted = False
    running = _execute(todo, model, controller, tf, cases_dir, workers, executor, scheduler,
                       dask_local) if todo else iter(())
    try:
        for row in running:
            rows[row["case_id"]] = row
            failures += row["status"] != "ok"
            if bar is not None:
                bar.update(1)
                bar.set_postfix(failures=failures)
    except KeyboardInterrupt:
        interrupted = True
        # the interrupt may have landed outside the executor (here, in the bar): stop its
        # workers all the same
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        running.close()
    finally:
        if bar is not None:
            bar.close()
    # reached only on success or Ctrl-C; any other failure leaves an earlier summary untouched
    # what is on disk counts: a worker may have finished a case the interrupt kept us from hearing of
    for cid in ids:
        if rows.get(cid) is None:
            rows[cid] = _done(cases_dir, cid)
    finished = [rows[cid] for cid in ids if rows.get(cid) is not None]
    _write_summary(out / "summary.csv", cases, finished)
    from .io import versions

    write_text_atomic(out / "sweep.json", json.dumps({
        "model": str(model), "controller": str(controller), "tf": tf, "versions": versions(),
        "cases": [{"case_id": cid, "overrides": _plain(c)} for cid, c in zip(ids, cases)],
        "finished": len(finished)}, indent=1))
    if interrupted:
        raise KeyboardInterrupt
    ordered = [rows[cid] for cid in ids]
    if plots:
        from .plots import plot_sweep

        plot_sweep(ordered, cases, out, cases_dir)
    return ordered


def _bar(total, initial, progress):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="case", desc="sweep", file=sys.stderr,
                dynamic_ncols=True)


def _ignore_sigint():
    """Workers leave Ctrl-C to the parent, which stops them."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _clean_stale(cases_dir):
    """Remove temporaries left by cases that were stopped mid-write."""
    for tmp in Path(cases_dir).glob(".*.tmp.*"):
        try:
            tmp.unlink()
        except OSError:
            pass


def _execute(todo, model, controller, tf, cases_dir, workers, executor, scheduler, dask_local):
    args = [(str(model), str(controller), tf, c, str(cases_dir)) for _, c in todo]
    if executor == "dask":
        yield from _execute_dask(args, scheduler, dask_local or workers)
        return
    n = workers or os.cpu_count() or 1
    if n == 1:
        for a in args:
            yield run_case(*a)
        return
    import multiprocessing
    from concurrent.futures.process import BrokenProcessPool

    # fork where there is one: no re-import of the caller's script (no __main__ guard needed),
    # and the workers inherit the model built once in this process
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    if method == "fork":
        _prepare(model, controller)  # built once here; the forked workers inherit it
    ctx = multiprocessing.get_context(method)
    pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_ignore_sigint)
    try:
        futures = [pool.submit(run_case, *a) for a in args]
        for fut in as_completed(futures):
            yield fut.result()
    except (KeyboardInterrupt, GeneratorExit):
        # Ctrl-C (here, or in the caller, which then closes this generator): stop at once;
        # cases being computed are dropped (their files are written atomically, so none is
        # half there) and finished ones stay on disk. A second interrupt is ignored.
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        workers_alive = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers_alive:
            proc.terminate()
        raise
    except BrokenProcessPool:
        raise SweepError("a worker process died (out of memory or killed); finished cases "
                         "are on disk, run the sweep again to resume.") from None
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _execute_dask(args, scheduler, local_workers):
    try:
        from dask.distributed import Client, LocalCluster, as_completed as dask_completed
    except ImportError:
        raise SweepError("the Dask executor needs dask.distributed: pip install 'flexarm[dask]'.") from None
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"cannot reach the Dask scheduler at {scheduler} ({exc}).") from None
        else:
            cluster = LocalCluster(n_workers=local_workers or 2, threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster)
        with client:
            futures = [client.submit(run_case, *a, pure=False) for a in args]
            for fut in dask_completed(futures):
                yield fut.result()
    finally:
        if cluster is not None:
            cluster.close()


def _fmt(v):
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def _write_summary(path, cases, rows):
    cols = _columns(cases)
    header = cols + SUMMARY_METRICS
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    for row in rows:
        flat = _flat(row["overrides"])
        w.writerow([_fmt(flat.get(c, "")) for c in cols] + [_fmt(row.get(m, "")) for m in SUMMARY_METRICS])
    with atomic_path(path) as tmp:
        Path(tmp).write_text(buf.getvalue())
