"""Trajectory optimisation of rest-to-rest PTP manoeuvres on the full flexible model.

The problem (start, target, horizon, objective, limits, the models it must serve) is kept
apart from its transcription into a nonlinear program, as rockit separates them:

- ``Collocation(degree, scheme)``: direct collocation (Radau by default, being stiffly
  accurate for the kHz torsion), with the accelerations as variables and the implicit
  equations M(q) qdd = rhs(q, qd, tau) at the collocation points (no M^-1).
- ``MultipleShooting(steps)``: each interval integrated by CasADi's implicit Radau
  integrator (the ``collocation`` plugin with its own Newton solver), shooting gaps closed.

CasADi Opti builds the NLP and IPOPT solves it. Start and end are static equilibria of the
flexible model under gravity (the sagged shape) at rest; after T the input holds the arm
there. Every solution should be checked by ``flexarm.verify`` (a CVODES replay) before it
is trusted.
"""

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import OptimizationError
from .io import atomic_path
from .linearize import static_input
from .outputs import tip_indices

__all__ = ["Collocation", "MultipleShooting", "Limits", "Objective", "PathConstraint",
           "Quantities", "optimize_ptp",
           "Trajectory", "OptimizationError"]


@dataclass
class Limits:
    """Bounds on the manoeuvre. ``None`` leaves a quantity free, except ``tau`` and ``rate``,
    whose ``None`` means "the model's": the ``[joints]`` table's ``tau_max`` and ``rate_max``
    when the model file gives them, else the defaults of :meth:`resolved`.

    Attributes
    ----------
    tau : tuple of float, optional
        ``|tau_j|`` per joint (N m for a revolute joint, N for a prismatic one), n_j values.
    rate : tuple of float, optional
        ``|qd_j|`` per joint (rad/s, m/s), n_j values.
    stroke_margin : float
        A prismatic joint stays inside [margin, L - margin], m.
    tip : float, optional
        Bound on the tip deflections ``|u|``, ``|v|``, m.
    T : tuple of float
        Bounds of a free horizon, s.
    """

    tau: tuple = None
    rate: tuple = None
    stroke_margin: float = 0.02
    tip: float = None
    T: tuple = (0.3, 5.0)

    def resolved(self, model, start, target, T=None):
        """A copy with ``tau`` and ``rate`` filled in for ``model`` and checked.

        Defaults, per joint j, when neither these limits nor the model file give them:

        - ``tau_j = 3 max(|g_j(start)|, |g_j(target)|) + 2 M_jj(target) 6 |dq_j| / T^2``: three
          times the larger static load (gravity and strain, at the static equilibria of start
          and target) plus twice the input that gives the joint's own inertia (the rigid
          joint-block diagonal of M, drive inertia included) the peak acceleration
          ``6 |dq_j| / T^2`` of a smoothstep from start to target in T, floored at 1e-3 of
          the largest joint's value (a joint that neither moves nor carries load still needs
          an input to hold it);
        - ``rate_j = 3 x 1.5 |dq_j| / T``: three times the smoothstep's peak rate, floored at
          0.5 rad/s for a revolute joint and 0.25 L m/s for a prismatic one (L its stroke).

        ``T`` is the horizon (the lower bound ``self.T[0]`` for a free one).

        Raises
        ------
        OptimizationError
            When a given ``tau`` or ``rate`` does not have one positive finite value per joint.
        """
        nj = model.ntau
        names = ", ".join(model.joint_names)
        out = Limits(**{f: getattr(self, f) for f in ("tau", "rate", "stroke_margin", "tip", "T")})
        joints = model.chain.spec["joints"]
        for key, file_key in (("tau", "tau_max"), ("rate", "rate_max")):
            value = getattr(self, key)
            if value is None and joints.get(file_key) is not None:
                value = joints[file_key]
            if value is None:
                continue
            arr = np.asarray(value, dtype=float).ravel()
            if arr.size != nj or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise OptimizationError(
                    f"Limits.{key} must give {nj} positive numbers, one per joint ({names}), "
                    f"got {tuple(np.asarray(value).ravel().tolist())}.")
            setattr(out, key, tuple(arr.tolist()))
        if out.tau is not None and out.rate is not None:
            return out
        horizon = float(T) if T is not None else float(self.T[0])
        start, target = np.asarray(start, float).ravel(), np.asarray(target, float).ravel()
        dq = np.abs(target - start)
        if out.tau is None:
            loads = []
            for joints_q in (start, target):
                q = np.zeros(model.nq)
                q[:nj] = joints_q
                q = model.static_equilibrium(model.check_q(q))
                loads.append(np.abs(static_input(model, q)))
            q = np.zeros(model.nq)
            q[:nj] = target
            M = np.array(model.dynamics.mass_matrix(model.check_q(q)))
            tau = 3 * np.maximum(*loads) + 2 * np.diag(M)[:nj] * 6 * dq / horizon**2
            out.tau = tuple(np.maximum(tau, 1e-3 * tau.max() if tau.max() > 0 else 1.0).tolist())
        if out.rate is None:
            floor = np.full(nj, 0.5)
            for j, L in model.chain.prismatic:
                floor[j] = 0.25 * L
            out.rate = tuple(np.maximum(3 * 1.5 * dq / horizon, floor).tolist())
        return out


@dataclass
class Objective:
    """Weighted sum: effort int |tau / tau_max|^2, residual vibration int (u_dot^2 + v_dot^2 +
    (l_phi phi_dot)^2) of the tip deformation rates (l_phi = 0.1 m turns twist into
    displacement), smoothness sum |Delta tau / tau_max|^2 / h of the input's steps (including
    those from the holding input at the start and to it at T), and time T. In a robust design
    the models after the first (nominal) one, which need not end at rest, add ``terminal``
    times the energy they still have at T: kinetic energy, and the strain energy of the
    modes about their static equilibrium at the target.

    The smoothness term keeps the piecewise-constant input from exciting modes the collocation
    grid cannot resolve (whose ringing the NLP would not see and the replay would). On the
    paper's PTP (N = 100) weights 0, 0.3, 1 and 3 gave residuals 1.2x, 2.9x, 20x and 118x (u)
    smaller than the LQI step's, and IPOPT converged in 93, 9, 15 and 12 iterations: 3 is the
    default."""

    effort: float = 1e-3
    vibration: float = 1e3
    time: float = 0.0
    twist_length: float = 0.1
    smoothness: float = 3.0
    terminal: float = 1e3  # per joule left at T in a robust design's further models


class Quantities:
    """The model's named quantities at a point of the transcription, for user terms: any
    :class:`flexarm.Outputs` name that needs no accelerations (``tip_position``, the tip
    fields, ``root_strain_<field>``, joint values and rates by name), as CasADi expressions
    of (q, qd)."""

    def __init__(self, model, q, qd):
        from .outputs import Outputs

        self._outputs, self._q, self._qd = Outputs(model), q, qd

    def __getitem__(self, name):
        if self._outputs.needs_acceleration([name]):
            raise OptimizationError(f"the quantity {name!r} needs accelerations; path terms "
                                    "take positions and rates.")
        return self._outputs.expression([name], self._q, self._qd, ca.SX.zeros(self._q.shape))

    @property
    def names(self):
        """The names a term may use."""
        return [n for n in self._outputs.names if not self._outputs.needs_acceleration([n])]


@dataclass
class PathConstraint:
    """A user's path constraint ``lower <= expression(v) <= upper`` at every node and
    collocation point of the manoeuvre, ``v`` the model's named :class:`Quantities`, e.g. a
    corridor on the tip's height: ``PathConstraint(lambda v: v["tip_position"][2],
    upper=0.49)``."""

    expression: object
    lower: float = -np.inf
    upper: float = np.inf
    name: str = "path constraint"

    def function(self, model):
        """CasADi Function (q, qd) -> the expression, the model's parameters bound."""
        s = model.dynamics.symbols
        q, qd = ca.SX.sym("q", model.nq), ca.SX.sym("qd", model.nq)
        try:
            expr = ca.SX(self.expression(Quantities(model, q, qd)))
        except (KeyError, TypeError, NotImplementedError, RuntimeError) as exc:
            raise OptimizationError(f"the {self.name} cannot be built on {model.name} "
                                    f"({str(exc).strip().splitlines()[-1][:120]}).") from None
        expr = ca.substitute(expr, s["p"], ca.DM(model.dynamics.parameter_values))
        return ca.Function("path_constraint", [q, qd], [ca.vec(expr)])


@dataclass
class Collocation:
    """Direct collocation: ``degree`` points per interval, ``"radau"`` or ``"legendre"``."""

    degree: int = 3
    scheme: str = "radau"

    def __post_init__(self):
        if self.scheme not in ("radau", "legendre"):
            raise OptimizationError(f"the collocation scheme must be 'radau' or 'legendre', "
                                    f"not {self.scheme!r}.")
        if int(self.degree) != self.degree or not 1 <= self.degree <= 9:
            raise OptimizationError(f"the collocation degree must be 1 to 9, got {self.degree}.")


@dataclass
class MultipleShooting:
    """Multiple shooting: each interval integrated by ``steps`` Radau finite elements."""

    steps: int = 2


@dataclass
class Trajectory:
    """An optimised manoeuvre: time grid, states at the interval ends, piecewise-constant
    inputs (plus the holding input after T), IPOPT's statistics and status."""

    t: np.ndarray
    q: np.ndarray  # (N+1, nq) per model: list when robust
    qd: np.ndarray
    tau: np.ndarray  # (N, nj)
    tau_hold: np.ndarray
    T: float
    status: str  # "ok" when IPOPT converged; otherwise "not_converged"
    message: str
    solve_s: float
    iterations: int
    objective: float
    stats: dict = field(default_factory=dict)
    models: list = field(default_factory=list)
    targets: list = field(default_factory=list)  # per model: the static equilibrium at the end
    metadata: dict = field(default_factory=dict)

    @property
    def target_q(self):
        """The static equilibrium the manoeuvre ends in (the first model's)."""
        return self.targets[0]

    def states(self, index=0):
        """(q, qd) at the interval ends, (N+1, nq) each, of model ``index`` (robust designs
        hold one per model)."""
        if isinstance(self.q, list):
            return self.q[index], self.qd[index]
        return self.q, self.qd

    def save(self, path):
        """Write NPZ (arrays, and a JSON ``metadata`` string with the status, solver
        statistics and whatever ``metadata`` holds: parameters, limits, versions), atomically."""
        robust = isinstance(self.q, list)
        meta = dict(self.metadata, status=self.status, message=self.message, T=self.T,
                    solve_s=self.solve_s, iterations=self.iterations, objective=self.objective,
                    stats=self.stats, models=self.models, robust=robust)
        arrays = {"t": self.t, "tau": self.tau, "tau_hold": self.tau_hold,
                  "q": np.array(self.q), "qd": np.array(self.qd), "targets": np.array(self.targets)}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, metadata=np.array(json.dumps(meta, default=float)),
                                    **arrays)
        return Path(path)

    @staticmethod
    def load(path):
        """Read a file written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["metadata"]))
            q, qd = data["q"], data["qd"]
            if meta.get("robust"):
                q, qd = list(q), list(qd)
            keys = ("status", "message", "T", "solve_s", "iterations", "objective", "stats",
                    "models")
            return Trajectory(t=data["t"], q=q, qd=qd, tau=data["tau"], tau_hold=data["tau_hold"],
                              targets=list(data["targets"]), metadata=meta,
                              **{k: meta[k] for k in keys})

    def input_at(self, t):
        """The input at time t (piecewise constant; the holding input after T)."""
        if t >= self.T:
            return self.tau_hold
        k = min(int(t / (self.T / self.tau.shape[0])), self.tau.shape[0] - 1)
        return self.tau[k]


def _rest_state(model, joints):
    q = np.zeros(model.nq)
    q[: model.ntau] = joints
    q = model.check_q(q)
    q = model.static_equilibrium(q)
    return q, static_input(model, q)


def _collocation_coefficients(d, scheme):
    """The points (0 first) and CasADi's own collocation coefficients (``collocation_coeff``):
    C[r, j] the derivative at point j of the Lagrange polynomial of point r, D its value at
    the interval's end and B its integral over the interval (column and entry 0 unused)."""
    roots = ca.collocation_points(d, scheme)
    C, D, B = (np.array(M) for M in ca.collocation_coeff(roots))
    C = np.hstack([np.zeros((d + 1, 1)), C])
    return np.append(0.0, roots), C, D.ravel(), np.append(0.0, B.ravel())


def optimize_ptp(model, start, target, T=1.5, N=50, objective=None, limits=None,
                 transcription="collocation", cases=None, models=None, robust="mean",
                 ipopt_options=None, derivatives="pointwise", warm_start=None, progress=False,
                 verbose=False, constraints=None):
    """Optimise the joint inputs of a rest-to-rest manoeuvre on the full flexible model.

    Parameters
    ----------
    model : flexarm.Model
    start, target : array_like
        Joint values (n_j); the modes start and end at the static deflection under gravity.
    T : float or None
        Horizon, s; ``None`` makes it free within ``limits.T`` (add ``objective.time``).
    N : int
        Intervals of piecewise-constant input.
    objective : Objective, optional
    limits : Limits, optional
    transcription : "collocation", "multiple_shooting", Collocation or MultipleShooting
        ``"collocation"`` is ``Collocation(3, "radau")``; ``"multiple_shooting"`` is
        ``MultipleShooting()``.
    cases : list of dict, optional
        Robust design: one input history for copies of ``model`` with these overrides each,
        given as for :func:`flexarm.sweep` (e.g. ``[{"payload.offset": [0, -0.07, 0]}, ...]``).
    models : list of Model, optional
        The same with the models given directly (``cases`` and ``models`` exclusive).
    robust : {"mean", "worst"}
        The vibration term of a robust design: the mean over the models, or the worst (as an
        epigraph variable, which keeps the NLP smooth). The first model ends at rest at the
        target; the others add ``objective.terminal`` times their energy left at T.
    ipopt_options : dict, optional
        Passed to IPOPT through CasADi (e.g. ``{"ipopt.max_iter": 200}``).
    derivatives : {"pointwise", "casadi"}
        ``"pointwise"`` (default) gives IPOPT the equations' Jacobian and Hessian assembled from
        symbolic per-point derivatives, about 7x cheaper than CasADi's own sweeps on the
        mapped residual; ``"casadi"`` leaves them to CasADi (same values, a check).
    warm_start : Trajectory, optional
        An earlier solution of the same problem (e.g. on a coarser grid) as the initial guess,
        interpolated onto this grid; by default a smooth rest-to-rest path.
    progress : bool
        Show IPOPT's iterations as a progress bar (tqdm).
    constraints : list of PathConstraint, optional
        The user's path constraints on the model's named quantities (positions and rates),
        at every node and collocation point of every model.

    Returns
    -------
    Trajectory
    """
    objective = objective or Objective()
    constraints = list(constraints or [])
    if not all(isinstance(c, PathConstraint) for c in constraints):
        raise OptimizationError("constraints must be a list of flexarm.PathConstraint.")
    limits = limits or Limits()
    transcription = _transcription(transcription)
    if cases is not None and models is not None:
        raise OptimizationError("give the robust design's cases or its models, not both.")
    if cases is not None:
        models = [model.with_overrides(c) for c in cases]
    models = list(models) if models else [model]
    if robust not in ("mean", "worst"):
        raise OptimizationError(f"robust must be 'mean' or 'worst', not {robust!r}.")
    if derivatives not in ("pointwise", "casadi"):
        raise OptimizationError(f"derivatives must be 'pointwise' or 'casadi', not {derivatives!r}.")
    if T is not None and not (np.isfinite(T) and T > 0):
        raise OptimizationError(f"the horizon T must be a positive number of seconds, got {T}.")
    nj = model.ntau
    start, target = np.asarray(start, float), np.asarray(target, float)
    if start.size != nj or target.size != nj:
        raise OptimizationError(f"start and target must give {nj} joint values.")
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)):
        raise OptimizationError(f"N must be a whole number of intervals, got {N!r}.")
    if N < 2:
        raise OptimizationError("N must be at least 2 intervals.")
    for j, L in model.chain.prismatic:
        for name, v in (("start", start[j]), ("target", target[j])):
            if not limits.stroke_margin <= v <= L - limits.stroke_margin:
                raise OptimizationError(
                    f"the {name} {model.chain.joints[j].name} = {v:g} m is outside the stroke "
                    f"with its margin [{limits.stroke_margin:g}, {L - limits.stroke_margin:g}] m.")
    limits = limits.resolved(model, start, target, T)
    needed = 2 * model.nq - (1 if T is None else 0)
    if nj * N < needed:
        raise OptimizationError(
            f"too few intervals: reaching rest at the target fixes {needed} end values "
            f"(2 x {model.nq} coordinates), which {N} intervals of {nj} inputs cannot meet; use "
            f"N >= {int(np.ceil(needed / nj))}.")
    tau_max = np.asarray(limits.tau, float)
    opti = ca.Opti()
    free_T = T is None
    Tv = opti.variable() if free_T else T
    T0 = T  # the horizon of the initial guess
    if free_T:
        opti.subject_to(opti.bounded(limits.T[0], Tv, limits.T[1]))
        T0 = warm_start.T if isinstance(warm_start, Trajectory) else 0.5 * sum(limits.T)
        opti.set_initial(Tv, T0)
    h = Tv / N
    U = opti.variable(nj, N)
    opti.subject_to(opti.bounded(-tau_max[:, None] @ np.ones((1, N)), U,
                                 tau_max[:, None] @ np.ones((1, N))))
    vib_terms, effort = [], ca.sumsqr(U / tau_max[:, None]) * h
    trajectories, heavy = [], []
    for m in models:
        q0, tau0 = _rest_state(m, start)
        qT, tauT = _rest_state(m, target)
        X, vib, guess_vars = _transcribe(opti, m, transcription, U, h, N, q0, objective, limits,
                                         heavy if derivatives == "pointwise" else None,
                                         rest=np.array([q0, qT]), constraints=constraints)
        opti.subject_to(X[:, 0] == np.concatenate([q0, np.zeros(m.nq)]))
        if not trajectories:
            opti.subject_to(X[:, -1] == np.concatenate([qT, np.zeros(m.nq)]))
        else:
            # one input cannot bring two arms of different inertia to rest at the same joint
            # values (J1 qdd = J2 qdd' = tau has no common solution), so only the first
            # (nominal) model must end at rest; the others pay for what is left at T
            vib = vib + objective.terminal * _energy_left(m, X[:, -1], qT)
        trajectories.append((m, X, q0, qT, tau0, tauT))
        vib_terms.append(vib)
        _set_initial(opti, guess_vars, U, N, T0, _guess(m, warm_start, len(trajectories) - 1,
                                                     q0, qT, tau0, tauT, T0, N))
    if robust == "worst" and len(vib_terms) > 1:
        vib = opti.variable()  # epigraph of the worst vibration
        opti.subject_to(ca.vertcat(*vib_terms) <= vib)
        opti.set_initial(vib, 0.0)
    else:
        vib = sum(vib_terms) / len(vib_terms)
    J = objective.effort * effort + objective.vibration * vib
    if objective.smoothness:
        *_, hold_start, hold_end = trajectories[0]  # the nominal model's holding inputs
        steps = ca.horzcat(U[:, 0] - hold_start, ca.diff(U, 1, 1), hold_end - U[:, -1])
        J = J + objective.smoothness * ca.sumsqr(steps / tau_max[:, None]) / h
    if free_T:
        J = J + objective.time * Tv
    opti.minimize(J)
    options = {"ipopt.max_iter": 500, "ipopt.tol": 1e-6, "ipopt.print_level": 5 if verbose else 0,
               "print_time": False, "ipopt.sb": "yes", "ipopt.mu_strategy": "adaptive"}
    if heavy:
        options.update(_pointwise_derivatives(opti, heavy))
    options.update(ipopt_options or {})
    opti.solver("ipopt", options)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="IPOPT iterations", unit=" it", leave=False)
        opti.callback(lambda i: bar.update(1))
    t0 = time.perf_counter()
    from .interrupts import raise_if_interrupted, recording  # issue 12: Ctrl-C is no failure

    raise_if_interrupted()  # a Ctrl-C that CasADi swallowed during the NLP build
    with recording() as sigint:
        try:
            sol = opti.solve()
            ok, getter = True, sol.value
        except RuntimeError:
            ok, getter = False, opti.debug.value
    if sigint.interrupted:  # IPOPT stopped by Ctrl-C: an interrupt, not "did not converge"
        raise KeyboardInterrupt
    solve_s = time.perf_counter() - t0
    if bar is not None:
        bar.close()
        opti.callback()
    stats = opti.stats()
    converged = ok and stats.get("return_status") == "Solve_Succeeded"
    status = "ok" if converged else "not_converged"
    message = stats.get("return_status", "")
    if status != "ok":
        message = _explain(message)
    Tval = float(getter(Tv)) if free_T else float(T)
    qs, qds = [], []
    for m, X, *_ in trajectories:
        Xv = np.array(getter(X))
        qs.append(Xv[: m.nq].T)
        qds.append(Xv[m.nq:].T)
    tauT = trajectories[0][5]
    return Trajectory(
        t=np.linspace(0, Tval, N + 1), q=qs[0] if len(qs) == 1 else qs,
        qd=qds[0] if len(qds) == 1 else qds, tau=np.array(getter(U)).T.reshape(N, nj),
        tau_hold=tauT, T=Tval, status=status, message=message, solve_s=solve_s,
        iterations=int(stats.get("iter_count", -1)), objective=float(getter(J)),
        stats={k: stats[k] for k in stats if k in ("return_status", "iter_count", "success")
               or k.startswith(("t_wall_nlp", "n_call_nlp"))},
        models=[m.name for m in models], targets=[tr[3] for tr in trajectories])


def _guess(m, warm, index, q0, qT, tau0, tauT, T0, N):
    """The initial guess ``at(t, k)``: (q, qd, qdd, tau) at times t in intervals k (arrays
    n x len(t)).

    Without a warm start: a smoothstep from one static equilibrium to the other, sampled at
    the interval starts and held over each interval, rates and accelerations zero, the inputs
    blended from one holding input to the other. (The problem is not convex and the guess
    matters; this one did best of those tried on the paper's PTP.) With one (an
    earlier solution, typically on a coarser grid): its states interpolated linearly in
    (rescaled) time, the accelerations their slopes, its inputs as they were."""
    if warm is None:
        def at(t, k):
            s = np.asarray(k, float) / N
            dq = (qT - q0)[:, None]
            zero = np.zeros((m.nq, s.size))
            return (q0[:, None] + dq * (3 * s**2 - 2 * s**3), zero, zero,
                    np.outer(tau0, 1 - (3 * s**2 - 2 * s**3)) + np.outer(tauT, 3 * s**2 - 2 * s**3))
        return at
    q_w, qd_w = warm.states(index)
    if q_w.shape[1] != m.nq:
        raise OptimizationError(f"the warm start has {q_w.shape[1]} coordinates, the model {m.nq}.")
    t_w = warm.t

    def at(t, k):
        tw = np.asarray(t) * warm.T / T0
        q = np.array([np.interp(tw, t_w, q_w[:, i]) for i in range(m.nq)])
        qd = np.array([np.interp(tw, t_w, qd_w[:, i]) for i in range(m.nq)])
        k = np.clip(np.searchsorted(t_w, tw, side="right") - 1, 0, len(t_w) - 2)
        qdd = ((qd_w[k + 1] - qd_w[k]) / (t_w[k + 1] - t_w[k])[:, None]).T * warm.T / T0
        tau = np.array([warm.input_at(x) if x < warm.T else warm.tau[-1] for x in tw]).T
        return q, qd * warm.T / T0, qdd * warm.T / T0, tau
    return at


def _set_initial(opti, guess_vars, U, N, T0, at):
    h = T0 / N
    nodes = np.linspace(0, T0, N + 1)
    Xv, S = guess_vars["nodes"]
    q, qd, _, _ = at(nodes, np.arange(N + 1))
    opti.set_initial(Xv, np.vstack([q, qd]) / S[:, None])
    if "collocation" in guess_vars:
        Xcv, S, Av, Sa, roots = guess_vars["collocation"]
        k = np.repeat(np.arange(N), len(roots))
        q, qd, qdd, _ = at(k * h + np.tile(roots, N) * h, k)
        opti.set_initial(Xcv, np.vstack([q, qd]) / S[:, None])
        opti.set_initial(Av, qdd / Sa[:, None])
    opti.set_initial(U, at(nodes[:-1] + 0.5 * h, np.arange(N))[3])


def _transcription(tr):
    if isinstance(tr, (Collocation, MultipleShooting)):
        return tr
    named = {"collocation": Collocation, "multiple_shooting": MultipleShooting}
    if tr not in named:
        raise OptimizationError(f"transcription must be 'collocation' or 'multiple_shooting' "
                                f"(or a Collocation / MultipleShooting), not {tr!r}.")
    return named[tr]()


def _explain(status):
    hints = {
        "Infeasible_Problem_Detected": "the limits cannot be met: the horizon is likely too "
                                       "short for the torque and rate bounds",
        "Maximum_Iterations_Exceeded": "IPOPT stopped at its iteration limit",
        "Restoration_Failed": "IPOPT could not restore feasibility: the limits are likely too "
                              "tight for the horizon",
        "Local_Infeasibility": "the limits cannot be met: the horizon is likely too short",
        "Error_In_Step_Computation": "IPOPT's linear systems became singular: the problem is "
                                     "likely degenerate or badly scaled (seen with offset "
                                     "payloads at N = 100); try another N or T",
        "Solved_To_Acceptable_Level": "IPOPT met only its looser 'acceptable' tolerance",
    }
    return f"{status}: {hints.get(status, 'IPOPT did not converge')}"


def _energy_left(m, x_end, q_target):
    """Kinetic energy at the end state plus the modes' strain energy about the static
    equilibrium at the target (quadratic, with M and K at that equilibrium), J."""
    n = m.nq
    M = np.array(m.dynamics.mass_matrix(q_target))
    fi = m.flexible_index
    K = np.array(m.dynamics.stiffness(q_target))[np.ix_(fi, fi)]
    qd = x_end[n:]
    dqf = ca.vertcat(*[x_end[i] - q_target[i] for i in fi])
    return 0.5 * ca.bilin(ca.DM(M), qd, qd) + 0.5 * ca.bilin(ca.DM(K), dqf, dqf)


def _tip_rates(m, qd):
    idx = tip_indices(m)
    return [sum(qd[i] for i in idx[k]) if idx[k] else 0 for k in ("u", "v", "phi")]


def _scales(m, rest):
    """Displacement scales: joints 1, modal deflections 1e-2 m, twists 1e-4 rad, or the
    static deflection at the start or the target where that is larger (an offset payload
    twists the link by 6e-4 rad at rest)."""
    idx = tip_indices(m)
    qs = np.ones(m.nq)
    qs[m.flexible_index] = 1e-2
    qs[idx["phi"]] = 1e-4
    return np.maximum(qs, np.max(np.abs(rest), axis=0))


def _transcribe(opti, m, tr, U, h, N, q0, objective, limits, heavy, rest, constraints=()):
    n, nj = m.nq, m.ntau
    p = ca.DM(m.dynamics.parameter_values)
    # variables scaled to order one by the displacement scales of _scales (unscaled, the tiny
    # torsion of a centred payload made the NLP ill-conditioned); rates x10 and accelerations
    # x100 of those
    qs = _scales(m, rest)
    S = ca.DM(np.concatenate([qs, 10 * qs]))
    Xv = opti.variable(2 * n, N + 1)
    X = ca.repmat(S, 1, N + 1) * Xv
    lengths = m.chain.prismatic
    rate = np.asarray(limits.rate, float)
    user = [(c, c.function(m)) for c in constraints]

    def path_constraints(Z):
        for j in range(nj):
            opti.subject_to(opti.bounded(-rate[j], Z[n + j, :], rate[j]))
        for j, L in lengths:
            opti.subject_to(opti.bounded(limits.stroke_margin, Z[j, :], L - limits.stroke_margin))
        if limits.tip is not None:
            g = tip_indices(m)
            for k in ("u", "v"):
                if g[k]:
                    tip = sum(Z[i, :] for i in g[k])
                    opti.subject_to(opti.bounded(-limits.tip, tip, limits.tip))
        for c, f in user:  # the user's terms, at every point
            values = f.map(Z.shape[1])(Z[:n, :], Z[n:, :])
            opti.subject_to(opti.bounded(c.lower, values, c.upper))

    def vibration_rate(Z):
        u, v, phi = _tip_rates(m, [Z[n + i, :] for i in range(n)])
        return ca.sumsqr(u) + ca.sumsqr(v) + objective.twist_length**2 * ca.sumsqr(phi)

    path_constraints(X)
    guess_vars = {"nodes": (Xv, np.array(S).ravel())}
    if isinstance(tr, Collocation):
        d = tr.degree
        points, C, D, B = _collocation_coefficients(d, tr.scheme)
        Xcv = opti.variable(2 * n, N * d)
        Xc = ca.repmat(S, 1, N * d) * Xcv
        Av = opti.variable(n, N * d)
        A = ca.repmat(ca.DM(100 * qs), 1, N * d) * Av
        guess_vars["collocation"] = (Xcv, np.array(S).ravel(), Av, 100 * qs, points[1:])
        # the compiled residual when IPOPT gets the point-by-point derivatives (its values only
        # are used); CasADi's own AD needs the symbolic one (the compiled one has no exact AD)
        implicit = (m.dynamics.compiled("implicit")[0] if heavy is not None
                    else m.dynamics.parametric["implicit"]).map(N * d)
        Uc = ca.horzcat(*[ca.repmat(U[:, k], 1, d) for k in range(N)])
        Z = ca.vertcat(Xc[:n, :], Xc[n:, :], A, Uc)  # the points' arguments (q, qd, qdd, tau)
        raw = implicit(Xc[:n, :], Xc[n:, :], A, Uc, ca.repmat(p, 1, N * d))
        # each row scaled so that its largest coefficient of the scaled accelerations is one:
        # 1 / max_j |M_ij(q0) a_j| with a_j the acceleration scales. (Scaling by the diagonal
        # alone blew the torsion rows of an offset payload up by 1e8: their inertia is tiny,
        # their coupling to bending through the payload is not.)
        Mq0 = np.abs(np.array(m.dynamics.mass_matrix(q0)))
        row_scale = 1.0 / np.max(Mq0 * (100 * qs)[None, :], axis=1)
        res = ca.diag(ca.DM(row_scale)) @ raw
        constraint = ca.vec(res) == 0
        opti.subject_to(constraint)
        if heavy is not None:
            heavy.append(_Residuals(m, Z, row_scale, constraint, raw))
        for k in range(N):
            pts = [X[:, k]] + [Xc[:, k * d + j] for j in range(d)]
            for j in range(1, d + 1):
                xp = sum(C[r, j] * pts[r] for r in range(d + 1))
                col = k * d + j - 1
                opti.subject_to(xp[:n] == h * Xc[n:, col])
                opti.subject_to(xp[n:] == h * A[:, col])
            end = sum(D[r] * pts[r] for r in range(d + 1))
            opti.subject_to(X[:, k + 1] == end)
        path_constraints(Xc)
        # the vibration integral by the collocation quadrature (weights B on the points)
        rates = []
        for j in range(1, d + 1):
            rates.append(B[j] * vibration_rate(Xc[:, j - 1::d]))
        vib = h * sum(rates)
    else:
        x = ca.SX.sym("x", 2 * n)
        u = ca.SX.sym("u", nj)
        hs = ca.SX.sym("h")
        f = m.dynamics.parametric["ode"](x, u, p)
        dae = {"x": x, "p": ca.vertcat(u, hs), "ode": hs * f}
        F = ca.integrator("shoot", "collocation", dae, 0.0, 1.0,
                          {"number_of_finite_elements": tr.steps, "interpolation_order": 3,
                           "collocation_scheme": "radau", "rootfinder": "newton"})
        Fm = F.map(N)
        out = Fm(x0=X[:, :-1], p=ca.vertcat(U, ca.repmat(h, 1, N)))
        opti.subject_to(X[:, 1:] == out["xf"])
        # trapezoidal vibration integral on the shooting nodes
        vib = h * (vibration_rate(X[:, 1:-1]) + 0.5 * vibration_rate(X[:, [0, -1]]))
    return X, vib, guess_vars


@dataclass
class _Residuals:
    """The equations of motion at K collocation points: the points' arguments z = (q, qd,
    qdd, tau) as columns of Z (linear in the NLP variables), the row scaling and the
    constraint ``vec(diag(scale) r(Z)) == 0`` that Opti holds."""

    model: object
    Z: ca.MX
    scale: np.ndarray
    constraint: ca.MX
    raw: ca.MX  # r(Z), unscaled


# Compiling the per-point derivatives of the spherical arm takes about 2 min once (then cached)
# and makes them about 2x faster than CasADi's VM: worth it from about 100 collocation points.
COMPILE_FROM_POINTS = 100


def _point_derivatives(m, compiled):
    """Per-point Jacobian and Hessian of the implicit equations
    (:meth:`flexarm.equations.Equations.point_derivatives`)."""
    return m.equations.point_derivatives(compiled)


def _pointwise_derivatives(opti, heavy):
    """IPOPT's constraint Jacobian and Lagrangian Hessian with the equations of motion
    differentiated point by point.

    CasADi's own derivatives of the mapped residual run forward-over-reverse sweeps on its
    virtual machine, about 12 ms per point for the Hessian of the spherical arm; the symbolic
    per-point Hessian (CSE, structural zeros) takes about 1.6 ms, and less compiled. The
    points' arguments are linear in the NLP variables, z = E x (E constant), so the
    residuals contribute E^T blockdiag(H_k) E to the Hessian and blockdiag(J_k) E to the
    Jacobian; CasADi differentiates everything else (collocation equations, bounds,
    objective) as usual.
    """
    x, g, lam_g = opti.x, opti.g, opti.lam_g
    ng = g.shape[0]
    lam_f = ca.MX.sym("lam_f")
    index_of = ca.Function("index_of", [lam_g], [ca.vertcat(*[ca.vec(opti.dual(b.constraint))
                                                              for b in heavy])])
    res_rows = np.array(index_of(np.arange(ng, dtype=float))).ravel().astype(int)
    other = np.setdiff1d(np.arange(ng), res_rows)
    # the other rows, with the residuals cut out of the graph so that differentiating them
    # does not sweep through the residuals again
    g_other = ca.graph_substitute(g, [b.raw for b in heavy],
                                  [ca.MX.zeros(b.raw.sparsity()) for b in heavy])[other.tolist()]
    J_other = ca.jacobian(g_other, x)
    H_other = ca.hessian(lam_f * opti.f + ca.dot(lam_g[other.tolist()], g_other), x)[0]
    jac_rows = [_select(other, ng).T @ J_other]
    hess = [H_other]
    start = 0
    compiled = sum(b.Z.shape[1] for b in heavy) >= COMPILE_FROM_POINTS
    for b in heavy:
        jac_pt, hess_pt = _point_derivatives(b.model, compiled)
        nz, K = b.Z.shape
        n = b.model.nq
        E = ca.evalf(ca.jacobian(ca.vec(b.Z), x))  # constant: z is linear in x
        p = ca.repmat(ca.DM(b.model.dynamics.parameter_values), 1, K)
        rows = res_rows[start:start + n * K]
        start += n * K
        scale = np.tile(b.scale, K)
        mu = ca.reshape(scale * lam_g[rows.tolist()], n, K)
        Js = jac_pt.map(K)(b.Z, p)
        Hs = hess_pt.map(K)(b.Z, mu, p)
        Jb = ca.diagcat(*ca.horzsplit(Js, nz))
        Hb = ca.diagcat(*ca.horzsplit(Hs, nz))
        jac_rows.append(_select(rows, ng).T @ (ca.diag(ca.DM(scale)) @ (Jb @ E)))
        hess.append(E.T @ Hb @ E)
    J = sum(jac_rows[1:], jac_rows[0])
    H = ca.triu(sum(hess[1:], hess[0]))
    p = opti.p
    return {"jac_g": ca.Function("jac_g", [x, p], [g, J], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("hess_lag", [x, p, lam_f, lam_g], [H],
                                    ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])}


def _select(rows, n):
    """The constant 0/1 matrix picking ``rows`` out of n."""
    return ca.DM(ca.Sparsity.triplet(len(rows), n, list(range(len(rows))),
                                     [int(r) for r in rows]), 1.0)
