"""Closed-loop simulation of the full nonlinear model with CasADi's SUNDIALS integrators.

The state is [q; qd; z] with z' = q_j - q_jd, the integrals of the LQI. CVODES integrates the
explicit ODE (BDF, Newton); IDAS the implicit DAE M(q) qdd - rhs = 0 with qdd algebraic. The
stroke of every prismatic joint is watched: a run whose r leaves (0, L) ends at the crossing,
located to 1e-6 s, with status ``"stroke_limit"``.
"""

import csv
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from .codegen import compile_function, last_library
from .errors import SimulationError
from .io import atomic_path, versions

__all__ = ["simulate", "SimulationResult", "tip_deformation"]

CHUNK_S = 0.5  # the stroke is checked between chunks of this length
MAX_OUTPUT_VALUES = 2e8  # samples x values per sample: ~1.6 GB per copy, a few copies made


def _tip_index(model):
    """Indices of the modal coordinates whose sums are the tip's u, v, phi (last flexible link)."""
    for link in reversed(model.chain.links):
        if not link.flexible:
            continue
        seg = link.segments[0]
        out = {"u": [], "v": [], "phi": []}
        for (kind, plane), (shapes, sl) in seg.slices().items():
            idx = list(range(sl.start, sl.stop))
            if kind == "bend":
                out["u" if plane == 0 else "v"] += idx
            elif kind == "torsion":
                out["phi"] += idx
        return out
    return {"u": [], "v": [], "phi": []}


def tip_deformation(model, q):
    """Tip deflections (u along the first bending plane, v the second) and twist phi of the
    last flexible link: the sums of its modal coordinates (modes are 1 at the tip).
    ``q`` is (nq,) or (nq, n_times)."""
    q = np.asarray(q)
    idx = _tip_index(model)
    return {k: (q[v].sum(axis=0) if v else np.zeros(q.shape[1:])) for k, v in idx.items()}


@dataclass
class SimulationResult:
    """Result of :func:`simulate`.

    Attributes
    ----------
    t : ndarray (n,)
    q, qd : ndarray (n, nq)
    z : ndarray (n, nj)
        Integral states.
    tau : ndarray (n, nj)
        Inputs at the output times.
    tip : dict of ndarray
        ``u``, ``v``, ``phi`` at the end effector.
    energy : ndarray (n,)
        T + V.
    status : str
        ``"ok"``, ``"stroke_limit"`` or ``"integrator_failure"``.
    message : str
    stats : dict
        Integrator statistics (steps, function and Jacobian evaluations).
    wall_s : float
        Wall time of the integration (model building and compilation excluded).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    z: np.ndarray
    tau: np.ndarray
    tip: dict
    energy: np.ndarray
    status: str
    message: str
    stats: dict
    wall_s: float
    coordinates: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)

    def summary(self):
        """Scalars users compare: peak, final and RMS tip deformation, final q, max r."""
        out = {"status": self.status, "message": self.message, "wall_s": self.wall_s,
               "t_end": float(self.t[-1]) if self.t.size else 0.0,
               "final_q": dict(zip(self.coordinates, self.q[-1].tolist())) if self.t.size else {}}
        prismatic = [i for i, c in enumerate(self.coordinates) if c in self.metadata.get("prismatic", [])]
        if prismatic and self.t.size:
            out["max_r"] = float(self.q[:, prismatic[0]].max())
        out["peak_tip"] = {k: float(np.max(np.abs(v))) if v.size else 0.0 for k, v in self.tip.items()}
        out["final_tip"] = {k: float(v[-1]) if v.size else 0.0 for k, v in self.tip.items()}
        out["rms_tip"] = {k: float(np.sqrt(np.mean(v**2))) if v.size else 0.0 for k, v in self.tip.items()}
        out["stats"] = self.stats
        return out

    def arrays(self):
        out = {"t": self.t, "q": self.q, "qd": self.qd, "z": self.z, "tau": self.tau,
               "energy": self.energy}
        out.update({f"tip_{k}": v for k, v in self.tip.items()})
        return out

    def save(self, path, csv_too=False):
        """Write NPZ (arrays + a JSON ``metadata`` string: parameters, controller, versions),
        atomically; with ``csv_too`` also a CSV of the histories beside it."""
        path = Path(path)
        meta = dict(self.metadata, summary=self.summary(), coordinates=self.coordinates)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, metadata=np.array(json.dumps(meta)), **self.arrays())
        if csv_too:
            buf = io.StringIO()
            w = csv.writer(buf)
            names = (["t"] + self.coordinates + [f"{c}_dot" for c in self.coordinates]
                     + [f"tau{j}" for j in range(self.tau.shape[1])] + ["tip_u", "tip_v", "tip_phi"])
            w.writerow(names)
            for k in range(self.t.size):
                w.writerow([self.t[k], *self.q[k], *self.qd[k], *self.tau[k], self.tip["u"][k],
                            self.tip["v"][k], self.tip["phi"][k]])
            with atomic_path(path.with_suffix(".csv")) as tmp:
                Path(tmp).write_text(buf.getvalue())
        return path

    @staticmethod
    def load(path):
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["metadata"]))
            tip = {k: data[f"tip_{k}"] for k in ("u", "v", "phi")}
            s = meta.get("summary", {})
            return SimulationResult(data["t"], data["q"], data["qd"], data["z"], data["tau"], tip,
                                    data["energy"], s.get("status", ""), s.get("message", ""),
                                    s.get("stats", {}), s.get("wall_s", 0.0),
                                    meta.get("coordinates", []), meta)


def _fast_functions(model, integrator):
    """The model's parametric ODE (or implicit residual), compiled when a compiler exists."""
    cache = model.dynamics.cache
    key = ("fast", integrator)
    if key in cache:
        return cache[key]
    dyn = model.dynamics
    s = dyn.symbols
    if integrator == "cvodes":
        f = dyn.parametric["ode"]
        x = ca.SX.sym("x", 2 * model.nq)
        fun = ca.Function(f"{model.name}_ode", [x, s["tau"], s["p"]], [f(x, s["tau"], s["p"])],
                          ["x", "tau", "p"], ["xdot"], {"cse": True})
    else:
        f = dyn.parametric["implicit"]
        fun = ca.Function(f"{model.name}_implicit", [s["q"], s["qd"], s["qdd"], s["tau"], s["p"]],
                          [f(s["q"], s["qd"], s["qdd"], s["tau"], s["p"])],
                          ["q", "qd", "qdd", "tau", "p"], ["residual"], {"cse": True})
    stats = {}
    compiled = compile_function(fun, with_jacobian=False, stats=stats)
    if compiled is not fun:
        # the integrator's Newton matrix by differences of the compiled code (as SUNDIALS
        # itself does by default); exact AD Jacobians stay available on model.dynamics
        compiled = ca.external(compiled.name(), last_library(compiled.name()),
                               {"enable_fd": True, "fd_method": "forward"})
    cache[key] = (compiled, stats)
    return cache[key]


def _closed_loop(model, controller, integrator):
    """MX expressions of the closed loop: (state, ode, alg, tau) for the chosen integrator."""
    fun, _ = _fast_functions(model, integrator)
    n, nj = model.nq, model.ntau
    p = ca.DM(model.dynamics.parameter_values)
    X = ca.MX.sym("X", 2 * n + nj)
    x, z = X[: 2 * n], X[2 * n:]
    xd = np.concatenate([controller.target_q, np.zeros(n)])
    err = x[list(controller.state_index)] - ca.DM(xd[controller.state_index])
    tau = -ca.mtimes(ca.DM(controller.K), ca.vertcat(err, z))
    e = x[:nj] - ca.DM(controller.target_q[:nj])
    if integrator == "cvodes":
        xdot = fun(x, tau, p)
        return {"x": X, "ode": ca.vertcat(xdot, e)}, tau, X, None
    qdd = ca.MX.sym("qdd", n)
    res = fun(x[:n], x[n:], qdd, tau, p)
    return {"x": X, "z": qdd, "ode": ca.vertcat(x[n:], qdd, e), "alg": res}, tau, X, qdd


def simulate(model, controller, q0, tf, dt, integrator="cvodes", rtol=1e-6, atol=1e-8,
             qd0=None, max_steps=200000):
    """Simulate the closed loop of the full nonlinear model.

    Parameters
    ----------
    model : flexarm.Model
    controller : flexarm.lqi.LQIController
    q0 : array_like
        Start configuration (nq values, or n_j joint values with the modes at rest at zero).
    tf, dt : float
        Final time and output step, s.
    integrator : {"cvodes", "idas"}
    rtol, atol : float
        The integrator's relative and absolute tolerances.
    qd0 : array_like, optional
        Start rates (default zero); the integral states start at zero.

    Returns
    -------
    SimulationResult
    """
    if integrator not in ("cvodes", "idas"):
        raise SimulationError(f"integrator must be 'cvodes' or 'idas', not {integrator!r}.")
    for name, v in (("tf", tf), ("dt", dt), ("rtol", rtol), ("atol", atol)):
        if not (np.isfinite(v) and v > 0):
            raise SimulationError(f"{name} must be a positive finite number, got {v}.")
    if dt > tf:
        raise SimulationError(f"dt ({dt} s) must not exceed tf ({tf} s).")
    samples, width = tf / dt + 1, 3 * model.nq + 2 * model.ntau + 4  # issue 12: bounded output
    if samples * width > MAX_OUTPUT_VALUES:
        raise SimulationError(
            f"tf / dt = {tf:g} / {dt:g} s gives {samples:.3g} output samples of {width} values, "
            f"about {samples * width * 8 * 3 / 2**30:.3g} GiB; at most {MAX_OUTPUT_VALUES:.0e} "
            "values are accepted: shorten tf or lengthen dt.")
    n, nj = model.nq, model.ntau
    q0 = np.asarray(q0, dtype=float).ravel()
    if q0.size == nj:
        q0 = np.concatenate([q0, np.zeros(n - nj)])
    q0 = model.check_q(q0, "the start q0")
    qd0 = np.zeros(n) if qd0 is None else model._vector(qd0, n, "qd0")
    dae, tau_expr, X, qdd_sym = _closed_loop(model, controller, integrator)
    tau_fun = ca.Function("tau", [X], [tau_expr])
    opts = {"abstol": atol, "reltol": rtol, "max_num_steps": max_steps}
    if integrator == "idas":
        # every (re)start gets consistent accelerations from the explicit equations, so IDAS
        # need not (and on restarts of stiff runs sometimes cannot) compute them itself
        opts["calc_ic"] = False
        opts["suppress_algebraic"] = True  # qdd carries the kHz torsion: no error test on it
    times = np.round(np.arange(0.0, tf + 0.5 * dt, dt) / dt) * dt
    times = times[times <= tf + 1e-12]
    stroke = model.chain.prismatic
    state = np.concatenate([q0, qd0, np.zeros(nj)])
    alg_guess = None
    if integrator == "idas":
        alg_guess = np.array(model.dynamics.explicit(q0, qd0, np.array(tau_fun(state)).ravel())).ravel()
    out = [state]
    stats = {"nsteps": 0, "nfevals": 0, "nlinsetups": 0, "njevals": 0, "chunks": 0}
    status, message = "ok", f"reached tf = {tf:g} s"
    t_start = time.perf_counter()
    k = 0
    steps_per_chunk = max(1, int(round(CHUNK_S / dt)))
    while k < times.size - 1:
        k_end = min(k + steps_per_chunk, times.size - 1)
        grid = list(times[k + 1:k_end + 1] - times[k])
        if alg_guess is not None:  # IDAS: consistent derivatives [qd; qdd; e] at the start
            opts["init_xdot"] = list(np.concatenate(
                [state[n:2 * n], alg_guess, state[:nj] - controller.target_q[:nj]]))
        F = ca.integrator("closed_loop", integrator, dae, 0.0, grid, opts)
        try:
            args = {"x0": state}
            if alg_guess is not None:
                args["z0"] = alg_guess
            res = F(**args)
        except RuntimeError as exc:
            from .interrupts import raise_if_interrupted  # issue 12: Ctrl-C is no failure

            raise_if_interrupted()
            status = "integrator_failure"
            message = f"the {integrator.upper()} integration failed after t = {times[k]:.6g} s: " \
                      f"{_solver_message(exc)}"
            break
        chunk = np.array(res["xf"]).T
        if alg_guess is not None:
            last = chunk[-1]
            alg_guess = np.array(model.dynamics.explicit(
                last[:n], last[n:2 * n], np.array(tau_fun(last)).ravel())).ravel()
        _accumulate(stats, F.stats())
        bad = _first_outside(chunk, stroke)
        if bad is not None:
            start = state if bad == 0 else chunk[bad - 1]
            t0 = times[k] if bad == 0 else times[k + bad]
            t_cross, last = _locate_crossing(dae, integrator, opts, start, t0, dt, stroke, alg_guess)
            out.extend(chunk[:bad])
            out.append(last)
            times = np.concatenate([times[: k + bad + 1], [t_cross]])
            status = "stroke_limit"
            j, L = _which(last, stroke)
            message = (f"the protruding length {model.coordinates[j]} left the stroke (0, {L:g}) m "
                       f"at t = {t_cross:.6f} s")
            break
        out.extend(chunk)
        state = chunk[-1]
        k = k_end
    wall = time.perf_counter() - t_start
    Xs = np.array(out)
    t = times[: Xs.shape[0]]
    q, qd, z = Xs[:, :n], Xs[:, n:2 * n], Xs[:, 2 * n:]
    tau = np.array(tau_fun.map(Xs.shape[0])(Xs.T)).T if Xs.shape[0] else np.zeros((0, nj))
    energy_map = model.dynamics.energy.map(Xs.shape[0])
    e = energy_map(q.T, qd.T)
    energy = (np.array(e[0]) + np.array(e[1])).ravel()
    stats["integrator"] = integrator
    stats["rtol"], stats["atol"] = rtol, atol
    meta = {
        "model": model.name, "model_file": str(model.path), "overrides": model.overrides,
        "parameters": model.parameters, "controller": controller.to_dict(),
        "q0": q0.tolist(), "tf": tf, "dt": dt, "versions": versions(),
        "prismatic": [model.coordinates[j] for j, _ in stroke],
    }
    return SimulationResult(t, q, qd, z, tau, tip_deformation(model, q.T), energy, status,
                            message, stats, wall, list(model.coordinates), meta)


def _solver_message(exc):
    text = str(exc)
    for token in ("CV_", "IDA_"):
        if token in text:
            start = text.index(token)
            return text[start:].split('"')[0].split("\n")[0].strip().rstrip(".") + "."
    return text.strip().splitlines()[-1][:200]


def _accumulate(total, st):
    total["chunks"] += 1
    for key in ("nsteps", "nfevals", "nlinsetups", "njevals"):
        if key in st:
            total[key] += int(st[key])


def _outside(state, stroke):
    return any(not (0.0 < state[j] < L) for j, L in stroke)


def _which(state, stroke):
    for j, L in stroke:
        if not (0.0 < state[j] < L):
            return j, L
    return stroke[0]


def _first_outside(chunk, stroke):
    for i, row in enumerate(chunk):
        if _outside(row, stroke):
            return i
    return None


def _locate_crossing(dae, integrator, opts, start, t0, dt, stroke, alg_guess):
    """Bisect the first time the stroke is left within (t0, t0 + dt]; returns (t, state at t)
    with the state at the boundary's inside (never past it by more than 1e-6 s of motion)."""
    lo, hi = 0.0, dt
    last_inside = start
    opts = {k: v for k, v in opts.items() if k != "init_xdot"}
    if alg_guess is not None:
        opts["calc_ic"] = True
    while hi - lo > 1e-6:
        mid = 0.5 * (lo + hi)
        F = ca.integrator("crossing", integrator, dae, 0.0, mid, opts)
        args = {"x0": start}
        if alg_guess is not None:
            args["z0"] = alg_guess
        try:
            x = np.array(F(**args)["xf"]).ravel()
        except RuntimeError:  # issue 12: Ctrl-C swallowed by CVODES is an interrupt
            from .interrupts import raise_if_interrupted

            raise_if_interrupted()
            raise
        if _outside(x, stroke):
            hi = mid
        else:
            lo, last_inside = mid, x
    return t0 + lo, last_inside
