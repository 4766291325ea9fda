"""Trajectory optimisation of PTP manoeuvres on the full flexible model.

The problem (:class:`PTPProblem`: the models it must serve, start, target, horizon,
objective, limits, constraints, the feedback inside the loop) is declared once and kept apart
from its transcription into a nonlinear program, as rockit separates them; each method owns
its transcription code and ``problem.solve(method)`` returns a :class:`~flexarm.Trajectory`:

- ``Collocation(N, degree, scheme)``: direct collocation (Radau by default, being stiffly
  accurate for the kHz torsion), with the accelerations as variables and the implicit
  equations M(q) qdd = rhs(q, qd, tau) at the collocation points (no M^-1).
- ``MultipleShooting(N, steps)``: each interval integrated by CasADi's implicit Radau
  integrator (the ``collocation`` plugin with its own Newton solver), shooting gaps closed.

CasADi Opti builds the NLP and IPOPT solves it. Start and end are by default static
equilibria of the flexible model under gravity (the sagged shape) at rest; after T the input
holds the arm there. User terms (:class:`~flexarm.optimize.objective.Term`,
:class:`~flexarm.optimize.objective.PathConstraint`) are CasADi expressions of the model's
named :class:`~flexarm.optimize.objective.Quantities`. Every solution should be checked by
``flexarm.optimize.verify`` (a CVODES replay) before it is trusted.
"""


from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from ..control.controllers import Controller
from ..errors import FlexarmError, OptimizationError
from ..modeling.limits import Limits
from ..modeling.outputs import tip_indices
from .derivatives import pointwise_derivatives
from .objective import Objective, PathConstraint, Term
from .solve import (FIRST_MAX_ITER, RELAXED_OPTIONS, WARM_START_OPTIONS, Attempt, Ledger,
                    ipopt_options as _ipopt_options, most_violated, describe, reason, run_ipopt)
from .trajectory import Trajectory
from .transcription import Collocation, MultipleShooting, Transcription, hermite, law_points

__all__ = ["DesignOptions", "PTPProblem", "Rung",
           "optimize_ptp", "quasi_static_path", "transcription_method", "END_RESTS", "LOOPS",
           "REST_BAND", "DYNAMIC_RANGE"]

#: What a closed-loop design may ask of the models after the first at T (PTPProblem's end_rest).
END_RESTS = ("nominal", "held", "all")
#: How the feedback may act inside the NLP (PTPProblem's loop).
LOOPS = ("sampled", "continuous")


@dataclass(frozen=True)
class DesignOptions:
    """How a design is asked for, validated once, here (by :class:`PTPProblem`, and up front
    by :func:`flexarm.studies.optimal_ptp.run_optimal_ptp` before any model is loaded or
    solved): ``robust`` (``"mean"`` or ``"worst"``), ``end_rest`` (one of
    :data:`END_RESTS`), ``loop`` (one of :data:`LOOPS`) and whether the feedback is inside
    the NLP (``closed_loop``; ``end_rest`` other than ``"nominal"`` needs it).

    Raises
    ------
    OptimizationError
        One sentence naming the option that is not valid.
    """

    robust: str = "mean"
    end_rest: str = "nominal"
    loop: str = "sampled"
    closed_loop: bool = False

    def __post_init__(self):
        if self.robust not in ("mean", "worst"):
            raise OptimizationError(f"robust must be 'mean' or 'worst', not {self.robust!r}.")
        if self.end_rest not in END_RESTS:
            raise OptimizationError(f"end_rest takes one of {', '.join(map(repr, END_RESTS))}, "
                                    f"not {self.end_rest!r}.")
        if self.loop not in LOOPS:
            raise OptimizationError(f"loop takes one of {', '.join(map(repr, LOOPS))}, not "
                                    f"{self.loop!r}.")
        if self.end_rest != "nominal" and not self.closed_loop:
            raise OptimizationError(f"end_rest={self.end_rest!r} is for a closed-loop design: "
                                    f"it needs the feedback that holds each model at T "
                                    f"(feedback=, or closed_loop=True).")


def _endpoint(model, value, what):
    """Joint values (rest) or ``{"q": joints, "qd": joint rates}`` as (q_j, qd_j, at_rest)."""
    nj = model.ntau
    if isinstance(value, dict):
        unknown = set(value) - {"q", "qd"}
        if unknown or "q" not in value:
            raise OptimizationError(f"the {what} as a dict takes 'q' (and 'qd'): joint values "
                                    f"and rates, got the keys {sorted(value)}.")
        q, qd = value["q"], value.get("qd", np.zeros(nj))
    else:
        q, qd = value, np.zeros(nj)
    try:
        q, qd = (np.asarray(v, dtype=float).ravel() for v in (q, qd))
    except (TypeError, ValueError):
        raise OptimizationError(f"the {what} must be numbers.") from None
    if q.size != nj or qd.size != nj:
        raise OptimizationError(f"start and target must give {nj} joint values (and rates).")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
        raise OptimizationError(f"the {what} has a non-finite value.")
    return q, qd, not np.any(qd)



def _feedback_functions(ctrl, model):
    """The controller's law and state update as one CasADi Function (t, x, xc, q_ref,
    qd_ref, tau_ref, x_ref) -> (u, xc_dot), or one sentence why it has none."""
    n, nj, nc = model.nq, model.ntau, ctrl.n_states
    if getattr(ctrl, "states_between_samples", False) or getattr(ctrl, "kind", "") == "mpc" \
            or type(ctrl).law is Controller.law and type(ctrl).feedback is Controller.feedback:
        raise OptimizationError(
            f"the controller {ctrl.name!r} cannot be put inside the NLP: its law must be a "
            "CasADi expression of the reference it is given, its states advancing by forward "
            "Euler over a sample (an LQI, LQR or PD; not an MPC, a continuous observer or a "
            "Python callable).")
    t, x, xc = ca.MX.sym("t"), ca.MX.sym("x", 2 * n), ca.MX.sym("xc", nc)
    qr, qdr, taur, xr = (ca.MX.sym(s, k) for s, k in
                         (("q_ref", nj), ("qd_ref", nj), ("tau_ref", nj), ("x_ref", 2 * n)))
    ref = {"q": qr, "qd": qdr, "tau": taur, "x": xr}
    try:
        u = ca.MX(ctrl.law(t, x, xc, ref))
        xcd = ca.MX(ctrl.state_derivative(t, x, xc, ref)) if nc else ca.MX.zeros(0)
        f = ca.Function("feedback", [t, x, xc, qr, qdr, taur, xr], [u, xcd])
    except (RuntimeError, TypeError, NotImplementedError, KeyError) as exc:
        raise OptimizationError(f"the controller {ctrl.name!r} has no CasADi law to put inside "
                                f"the NLP ({str(exc).strip().splitlines()[-1][:120]}).") from None
    if f.size1_out(0) != nj:
        raise OptimizationError(f"the controller {ctrl.name!r} gives {f.size1_out(0)} inputs, "
                                f"{model.name} has {nj}.")
    return f



class PTPProblem:
    """A point-to-point manoeuvre, declared once and solved by any :class:`.Transcription`
    (rockit's split of problem and method).

    Parameters
    ----------
    models : flexarm.Model or list of Model
        The arm; several (e.g. payload cases, :meth:`flexarm.Model.with_overrides`) for a
        robust design: one feedforward input for all, the first one nominal.
    start, target : array_like or dict
        Joint values (n_j): rest at the static equilibrium under gravity (the sagged
        shape); or ``{"q": joint values, "qd": joint rates}``. A moving start has its modes at
        the static deflection with zero rates; a moving target fixes the joints and their
        rates only (the modes free) and holds the last input after T. Rest at the target
        holds the joints and their rates exactly and each mode and its rate within
        :data:`~flexarm.optimize.problem.REST_BAND` of its size (see ``_rest_at_end``).
    horizon : float or "free"
        T, s; ``"free"`` (or None) makes it a variable within ``limits.T`` (give
        ``objective.time``; with ``limits.residual_energy`` a minimum-time move whose
        residual vibration is bounded).
    objective : Objective, optional
    limits : Limits, optional
        Drive limits; ``None`` entries are the model file's or the defaults of
        :meth:`~flexarm.Limits.resolved`.
    constraints : list of PathConstraint, optional
        Held at every node and collocation point of every model.
    robust : {"mean", "worst"}
        The vibration term over several models: their mean, or the worst (an epigraph
        variable, which keeps the NLP smooth).
    feedback : Controller or list of Controller, optional
        Closed-loop design: each model's input is this controller's law (one per model, or one
        for all), following the first model's trajectory (cubic Hermite interpolation of its
        interval ends, as :func:`flexarm.trajectory_reference` gives it to
        :func:`flexarm.simulate`) with the feedforward as its reference input. The first model ends
        at rest at its static equilibrium at the target with its controller holding it there
        (the law gives its holding input at T); the others, which the loop settles after T,
        pay ``objective.terminal`` times what is left to settle: their energy left plus the
        squared difference between the law's output at T and their holding input (in units
        of the input bounds). Without feedback one open-loop input serves all models: the
        first ends at rest, the others pay ``objective.terminal`` times their energy left.
    end_rest : {"nominal", "held", "all"}
        What a closed-loop design asks of the models after the first at T. ``"nominal"``:
        they pay for what is left to settle, as above. ``"held"``: each controller's output
        at T is exactly its model's holding input (hard; its integrator has no static error
        left to wind out after T), and each pays ``objective.terminal`` times its energy
        left; on the paper's two payloads (N = 100, sampled loop, ``Objective(terminal=1e4,
        twist_length=1.0)``, from the nominal design) the offset case then rings 5.9x (u),
        18x (v) and 1.4x (phi) less than the nominal design tracked by the LQI. With more
        than two models the held rows become nearly dependent (the responses are nearly
        linear in the payload) and IPOPT stalls: use ``"nominal"`` there (the paper's five
        payloads: 31 iterations, 148 s at N = 100).
        ``"all"``: every model must end at rest, held (hard constraints; IPOPT crawls on
        them: the integrator of each loop must be at its steady state at T, which only the
        plants' differences can steer).
    loop : {"sampled", "continuous"}
        How the feedback acts inside the NLP. ``"sampled"``: the law at the interval starts,
        held over the interval, its states by forward Euler, as ``controller.sampled(T / N)``
        runs (refused when that sampled loop is unstable). ``"continuous"``: the law at
        every collocation point, its states collocated with the plant's, as the continuous
        controller runs in :func:`flexarm.simulate` (:class:`~flexarm.Collocation` only; its replay
        agrees with the NLP 10x closer, but IPOPT converges on it less often: see the
        README).
    """

    def __init__(self, models, start, target, horizon=1.5, objective=None, limits=None,
                 constraints=None, robust="mean", feedback=None, end_rest="nominal",
                 loop="sampled"):
        from ..modeling.model import Model

        models = list(models) if isinstance(models, (list, tuple)) else [models]
        if not models or not all(isinstance(m, Model) for m in models):
            raise OptimizationError("models must be a flexarm Model or a list of them.")
        model = models[0]
        if any(m.nq != model.nq or m.ntau != model.ntau for m in models):
            raise OptimizationError("the models of a robust design must share their coordinates.")
        self.models = models
        self.objective = objective or Objective()
        if not isinstance(self.objective, Objective):
            raise OptimizationError("objective must be a flexarm.Objective.")
        self.constraints = list(constraints or [])
        if not all(isinstance(c, PathConstraint) for c in self.constraints):
            raise OptimizationError("constraints must be a list of flexarm.PathConstraint.")
        if not all(isinstance(t, Term) for t in self.objective.terms):
            raise OptimizationError("Objective.terms must be a list of flexarm.Term.")
        self.options = DesignOptions(robust, end_rest, loop, feedback is not None)
        self.robust, self.end_rest, self.loop = robust, end_rest, loop
        if horizon is None or (isinstance(horizon, str) and horizon == "free"):
            self.T = None
        elif isinstance(horizon, str) or isinstance(horizon, bool) or \
                not isinstance(horizon, (int, float, np.integer, np.floating)) or \
                not (np.isfinite(horizon) and horizon > 0):
            raise OptimizationError(f"the horizon T must be a positive number of seconds or "
                                    f"'free', got {horizon!r}.")
        else:
            self.T = float(horizon)
        self.start = _endpoint(model, start, "start")
        self.target = _endpoint(model, target, "target")
        limits = limits or Limits()
        for j, L in model.chain.prismatic:
            for name, v in (("start", self.start[0][j]), ("target", self.target[0][j])):
                if not limits.stroke_margin <= v <= L - limits.stroke_margin:
                    raise OptimizationError(
                        f"the {name} {model.chain.joints[j].name} = {v:g} m is outside the "
                        f"stroke with its margin [{limits.stroke_margin:g}, "
                        f"{L - limits.stroke_margin:g}] m.")
        self.limits = limits.resolved(model, self.start[0], self.target[0], self.T)
        if self.T is None and not self.objective.time:
            raise OptimizationError("a free horizon needs a time weight (Objective.time > 0).")
        self.feedback = None
        if feedback is not None:
            fb = list(feedback) if isinstance(feedback, (list, tuple)) else [feedback] * len(models)
            if len(fb) != len(models):
                raise OptimizationError(f"feedback must be one controller or one per model "
                                        f"({len(models)}), got {len(fb)}.")
            if not all(isinstance(c, Controller) for c in fb):
                raise OptimizationError("feedback must be flexarm controllers.")
            for c, m in zip(fb, models):
                try:
                    c.check_model(m)
                except FlexarmError as exc:
                    raise OptimizationError(str(exc)) from None
            if not self.target[2]:
                raise OptimizationError("a closed-loop design ends at rest: give the target as "
                                        "joint values.")
            self.feedback = fb
            self._laws = [_feedback_functions(c, m) for c, m in zip(fb, models)]

    @property
    def closed_loop(self):
        """True when the feedback is inside the NLP."""
        return self.feedback is not None

    def solve(self, method=None, guess=None, ipopt_options=None, derivatives="pointwise",
              progress=False, verbose=False, ladder=True):
        """Transcribe the problem by ``method`` and solve it with IPOPT.

        Parameters
        ----------
        method : Transcription, optional
            :class:`~flexarm.Collocation` (default ``Collocation(50)``) or :class:`~flexarm.MultipleShooting`.
        guess : Trajectory, optional
            An earlier solution (e.g. on a coarser grid) as the initial guess, interpolated
            onto this grid; by default a smoothstep from rest to rest. A continuation from a
            nearby problem's solution usually wants ``ipopt_options=WARM_START_OPTIONS`` too.
        ipopt_options : dict, optional
            Passed to IPOPT through CasADi (e.g. ``{"ipopt.max_iter": 200}``).
        derivatives : {"pointwise", "casadi"}
            ``"pointwise"`` gives IPOPT the equations' Jacobian and Hessian assembled from
            symbolic per-point derivatives (collocation only); ``"casadi"`` leaves them to
            CasADi (same values, a check).
        progress : bool
            IPOPT's iterations as a progress bar (tqdm).
        verbose : bool
            IPOPT's own output.
        ladder : bool
            When the solve fails or stalls (no convergence within
            :data:`~flexarm.optimize.solve.FIRST_MAX_ITER` iterations unless
            ``ipopt_options`` set ``ipopt.max_iter``), try the rungs of the ladder in turn, each
            warm-starting the next: the quasi-static path as guess; the modes' rest at T
            priced instead of banded, then the band from that solution; a coarse grid, then
            the asked one; looser tolerances, then tightened. When two attempts on the asked
            grid find the banded problem infeasible only the priced rest is tried; when it
            alone converges it is the answer, less accurate: ``metadata["rest_at_T"]`` and
            the message say how far from rest its modes end (a grid too coarse for the
            inputs to bring them within the band). A ``ipopt.max_iter`` of the caller's caps
            every attempt. Every attempt is in the Trajectory's ``attempts``.

        Returns
        -------
        Trajectory
            ``status`` ``"ok"`` only when IPOPT reports Solve_Succeeded, on the asked problem
            or, as the ladder's answer of last resort, on it with the modes' rest priced
            (``metadata["rest_at_T"]`` and the message then say so); otherwise the message
            and ``metadata["failure"]`` say why (infeasible, iteration limit or numerical) and
            which constraint is most violated (its name, what row of it, and the time).
        """
        method = self.check_method(method, guess, derivatives)
        user = dict(ipopt_options or {})
        attempts, last, banded = [], {}, []  # banded: the attempts on the banded problem

        def attempt(rung, start):
            nlp = self.build(rung.method, start, derivatives, rung.rest)
            solved = run_ipopt(nlp.opti, _ipopt_options(
                verbose, self.closed_loop,
                pointwise_derivatives(nlp.opti, nlp.heavy) if nlp.heavy else None,
                rung.options), progress)
            attempts.append(Attempt(rung.what, rung.method.N, solved.iterations,
                                    round(solved.solve_s, 3), solved.return_status,
                                    reason(solved.return_status)))
            if rung.rest == "band":
                banded.append(attempts[-1])
            last.update(nlp=nlp, solved=solved)
            return self.trajectory(nlp, solved)

        first = dict(user)
        if ladder:  # a stall hands over to the ladder instead of running 500 iterations
            first.setdefault("ipopt.max_iter", FIRST_MAX_ITER)
        traj = attempt(Rung("as asked" if guess is None else "from the given guess", method,
                            None, first), guess)
        rungs = self._ladder(method, guess, user) if ladder else []
        final, tried, priced = True, True, None  # the last attempt answers the asked
        # problem; it ran; the converged solution with the modes' rest priced, if any
        for rung in rungs:
            if traj.status == "ok" and final:
                break
            if sum(a.reason == "infeasible" and a.N == method.N for a in banded) >= 2 \
                    and rung.rest == "band":
                continue  # banded, infeasible on the asked grid from two starts: only the
                # priced rest
            continues = rung.start is not None and rung.start is not _consistent
            if continues and not tried:
                continue  # its predecessor (a coarse grid) was not taken
            start = guess if rung.start is None else rung.start(traj)
            tried = False
            if isinstance(start, Trajectory) and start is not guess and not all(
                    np.all(np.isfinite(np.asarray(a, float)))
                    for a in (start.tau, start.q, start.qd)):
                continue  # a diverged iterate is no guess
            try:
                self.check_method(rung.method, start, derivatives)
            except OptimizationError:  # a rung this problem cannot take (e.g. too few intervals)
                continue
            traj = attempt(rung, start)
            tried = True
            if rung.rest == "penalty" and traj.status == "ok":
                # a feasible point of the asked problem at best, not its optimum: the band
                # again from it; if that fails the priced rest is the answer
                priced = self._priced(traj, last["nlp"], last["solved"])
                traj = attempt(Rung("the rest band again from the priced solution", method,
                                    _same, dict(WARM_START_OPTIONS, **user)), traj)
            # a coarse grid's or a looser tolerance's solution is only a guess for the next
            final = rung.method.N == method.N and rung.options.get("ipopt.tol") == \
                user.get("ipopt.tol", rung.options.get("ipopt.tol")) and \
                rung.what != "relaxed tolerances"
            if not final and traj.status == "ok":
                traj.status = "not_converged"  # never the answer on its own
        if priced is not None and not (traj.status == "ok" and final):
            # the band is out of the grid's reach: the priced rest is the answer, less
            # accurate (its message and the replay say by how much)
            return self._finish(priced, attempts, None, None)
        return self._finish(traj, attempts, last["nlp"], last["solved"])

    def _priced(self, traj, nlp, solved):
        """The Trajectory of the ladder's priced-rest rung with how far from rest its modes
        end at T (``metadata["rest_at_T"]``: the largest distance in units of the band, which
        mode, and whether it is within) and, when outside the band, so in its message."""
        expressions, labels = zip(*nlp.away)
        labels = [lab for per_model in labels for lab in per_model]
        away = np.abs(np.array(solved.value(ca.vertcat(*expressions)), float).ravel())
        worst = int(np.argmax(away))
        within = bool(away[worst] <= 1.0)
        traj.metadata["rest_at_T"] = {"priced": True, "within_band": within,
                                      "band_multiple": float(away[worst]),
                                      "worst": labels[worst]}
        if within:
            traj.message = ("IPOPT converged with the modes' rest at T priced (their energy "
                            "left) instead of banded; they end within the rest band: a "
                            "feasible point of the asked problem, not its optimum (the band "
                            "from it did not converge)")
        else:
            traj.message = (
                f"IPOPT converged with the modes' rest at T priced instead of banded: this "
                f"grid cannot bring them within the rest band (REST_BAND {REST_BAND:g} of "
                f"their size); {traj.metadata['rest_at_T']['worst']} ends {away[worst]:.3g} "
                f"times the band from rest at T. The replay says how much rings on; a finer "
                f"grid (larger N) or a longer T brings it to rest")
        return traj

    def _ladder(self, method, guess, user):
        """The :class:`Rung` records tried after a failed or stalled solve: without the
        caller's guess, the dynamically consistent one (:func:`quasi_static_path`,
        :data:`CONSISTENT`); when the problem asks modes to end at rest, their rest priced
        instead of banded (on a grid too coarse for the inputs to bring an unresolved mode
        within the band the banded problem is infeasible while the manoeuvre is not; the
        solve then tries the band again from that solution); a coarse grid (a quarter of
        the intervals), then the asked grid from its solution; looser tolerances, then the
        same problem tightened from that solution. Each continuation starts from its
        predecessor with IPOPT's warm-start options (a small barrier parameter keeps the
        guess)."""
        tight = dict(WARM_START_OPTIONS, **user)
        rungs = []
        if guess is None:
            rungs.append(Rung("the quasi-static path and its inverse dynamics as guess", method,
                              _consistent, dict(user)))
        if self._rests_modes():  # then the band again from its solution (see solve)
            rungs.append(Rung("the modes' rest at T priced (their energy left) instead of "
                              "banded", method, None, dict(user), rest="penalty"))
        coarse_N = max(4, method.N // 4)
        if coarse_N < method.N:
            coarse = replace(method, N=coarse_N)
            rungs += [Rung(f"coarse grid (N = {coarse_N})", coarse, None,
                           dict({"ipopt.max_iter": 300}, **user)),
                      Rung(f"the asked grid (N = {method.N}) from the coarse solution", method,
                           _same, tight)]
        rungs += [Rung("relaxed tolerances", method, None, dict(RELAXED_OPTIONS, **{
                      k: v for k, v in user.items() if k not in ("ipopt.tol",
                                                               "ipopt.acceptable_tol")})),
                  Rung("tight tolerances from the relaxed solution", method, _same, tight)]
        return rungs

    def _rests_modes(self):
        """Whether the first model must end with its modes at rest within the band: a rest
        target on a model with modes, without the residual-energy bound an open-loop problem
        takes instead of the band."""
        bounded = self.limits.residual_energy is not None and not self.closed_loop
        return bool(self.target[2]) and not bounded and self.models[0].nq > self.models[0].ntau

    def _finish(self, traj, attempts, nlp, solved):
        """The last attempt's Trajectory with every attempt recorded, its solve time the sum
        of all of them, and, when it did not converge, why (:func:`~.solve.reason`) and the
        most violated constraint at IPOPT's last iterate in its message and metadata."""
        traj.attempts = [a.to_dict() for a in attempts]
        traj.solve_s = float(sum(a.solve_s for a in attempts))
        if traj.status != "ok":
            worst = most_violated(nlp.opti, solved.value, nlp.ledger, traj.T)
            failure = {"reason": reason(solved.return_status), **(worst or {})}
            traj.metadata["failure"] = failure
            tried = "; ".join(f"{a.what}: {a.return_status} after {a.iterations} iterations"
                              for a in attempts)
            where = f"; most violated: {describe(worst)}" if worst else ""
            traj.message = f"{failure['reason']} ({traj.message}){where}; tried: {tried}"
        return traj

    def check_method(self, method, guess=None, derivatives="pointwise"):
        """The transcription ``method`` (default ``Collocation()``) checked against this
        problem, with the guess and the derivatives' kind (as :meth:`solve` takes them).

        Raises
        ------
        OptimizationError
            One sentence naming what cannot be solved.
        """
        method = method if method is not None else Collocation()
        if not isinstance(method, Transcription):
            raise OptimizationError(f"the method must be a Collocation or a MultipleShooting, "
                                    f"not {type(method).__name__}.")
        method.check()
        if derivatives not in ("pointwise", "casadi"):
            raise OptimizationError(f"derivatives must be 'pointwise' or 'casadi', not "
                                    f"{derivatives!r}.")
        if guess is not None and guess is not CONSISTENT and not isinstance(guess, Trajectory):
            raise OptimizationError(f"the guess must be a Trajectory, not {type(guess).__name__}.")
        N, n, nj = method.N, self.models[0].nq, self.models[0].ntau
        free_T = self.T is None
        needed = (2 * n if self.target[2] else 2 * nj) - (1 if free_T else 0)
        if nj * N < needed:
            raise OptimizationError(
                f"too few intervals: the end fixes {needed} values, which {N} intervals of {nj} "
                f"inputs cannot meet; use N >= {int(np.ceil(needed / nj))}.")
        if self.closed_loop and self.loop == "sampled" and not free_T:
            rho = self.sampled_spectral_radius(self.T / N)
            if rho >= 1.0:
                raise OptimizationError(
                    f"the feedback sampled at the input intervals (T / N = "
                    f"{1e3 * self.T / N:.3g} ms) is unstable on the linearisation at the target "
                    f"(spectral radius {rho:.3g}); use more intervals, or the law at every "
                    f"collocation point (loop='continuous', --loop continuous).")
        if self.closed_loop and self.loop == "continuous":
            method.law_fractions()  # refused by a transcription that cannot hold it
        return method

    def build(self, method, guess=None, derivatives="pointwise", rest="band"):
        """The NLP of this problem transcribed by ``method`` (checked by
        :meth:`check_method`), its variables seeded from ``guess`` (a :class:`~flexarm.Trajectory`,
        or None for the default guess): a record of the Opti problem and what :meth:`trajectory`
        reads back. ``rest="penalty"`` asks the modes of the models that must end at rest to
        rest at T as closely as the grid allows (``objective.vibration`` times
        ``objective.terminal`` per joule of their energy left, as the further models of a
        robust design pay) instead of within
        :data:`~flexarm.optimize.problem.REST_BAND` (a rung of the ladder: on a grid too
        coarse for the band)."""
        N, models, objective, limits = method.N, self.models, self.objective, self.limits
        model = models[0]
        nj, n = model.ntau, model.nq
        free_T = self.T is None
        fractions = method.law_fractions() if self.closed_loop and self.loop == "continuous" \
            else None
        tau_max = np.asarray(limits.tau, float)
        opti = ca.Opti()
        ledger = Ledger(opti)  # the constraints by name, for a failure's diagnosis
        Tv = opti.variable() if free_T else self.T
        T0 = self.T
        if free_T:
            ledger.add("horizon bounds", opti.bounded(limits.T[0], Tv, limits.T[1]))
            T0 = guess.T if isinstance(guess, Trajectory) else 0.5 * sum(limits.T)
            opti.set_initial(Tv, T0)
        h = Tv / N
        # the inputs in units of their bounds (of order one, whatever the drives' sizes)
        Uv = opti.variable(nj, N)
        U = ca.diag(ca.DM(tau_max)) @ Uv
        intervals = (np.arange(N) + 0.5) / N
        ledger.add("input bounds", opti.bounded(-1.0, Uv, 1.0), intervals)
        heavy = [] if derivatives == "pointwise" else None
        (qs0, qds0, _), (qsT, qdsT, rest_end) = self.start, self.target
        cases, vib_terms, user = [], [], 0  # cases: a _Case per model
        away = []  # the resting models' modes at T from rest (see _rest)
        hold = None
        if self.closed_loop:
            hold = opti.variable(nj)  # the feedforward after T (the reference's holding input)
            ledger.add("holding input bounds", opti.bounded(-tau_max, hold, tau_max), [1.0])
        for i, m in enumerate(models):
            at_start, at_end = m.rest(qs0), m.rest(qsT)
            q0, tau0, qT, tauT = at_start.q, at_start.tau, at_end.q, at_end.tau
            x0 = np.concatenate([q0, np.r_[qds0, np.zeros(n - nj)]])
            if hold is None and i == 0:
                hold = ca.DM(tauT) if rest_end else U[:, -1]
            Ui = U
            if self.closed_loop:  # the input the drives apply: the controller's law
                K = N if fractions is None else N * len(fractions)
                Uiv = opti.variable(nj, K)
                Ui = ca.diag(ca.DM(tau_max)) @ Uiv
                ledger.add(f"input bounds of {m.name}", opti.bounded(-1.0, Uiv, 1.0),
                           intervals if K == N else np.add(*law_points(N, fractions)) / N)
            path = quasi_static_path(m, q0, qT, T0)(np.linspace(0.0, T0, 41))[0].T
            scales = _scales(m, np.vstack([q0, path, qT]), T0, N, limits.speed)
            grid = method.transcribe(opti, m, Ui, h, scales, q0, heavy, ledger,
                                     input_scale=tau_max)
            X = grid.X
            Sx = ca.DM(1.0 / grid.scale)  # rows of X in units of each state's scale
            ledger.add(f"start state of {m.name}", Sx * (X[:, 0] - x0) == 0, [0.0],
                       _state_labels(m))
            vib = grid.integrate(lambda Z, Uz, m=m: _vibration_rate(m, Z, objective))
            if self.closed_loop:
                law, nc = self._laws[i], self.feedback[i].n_states
                xc0 = np.asarray(self.feedback[i].initial_state(x0), float).ravel()
                Xr = X if i == 0 else cases[0].X  # the reference: the first model's nodes
                Xc = self._close_loop(ledger, law, nc, grid, Ui, Xr, U, h, N, xc0, fractions)
                # the law's output at T less the model's holding input, in units of the input
                # bounds (zero: the controller holds the model where it is)
                q_end = cases[0].qT if i else qT
                u_end, _ = law(Tv, X[:, N], Xc[:, N], q_end[:nj], np.zeros(nj), hold,
                               np.concatenate([q_end, np.zeros(n)]))
                held = ca.DM(1.0 / np.asarray(limits.tau, float)) * (u_end - tauT)
                if i == 0 or self.end_rest == "all":  # at rest, its controller holding it
                    vib = vib + self._rest(ledger, m, X, Sx, qT, rest, away)
                    ledger.add(f"controller holding {m.name} at T", held == 0, [1.0])
                elif self.end_rest == "held":  # its controller holds it at T; it rings on
                    ledger.add(f"controller holding {m.name} at T", held == 0, [1.0])
                    vib = vib + objective.terminal * _energy_left(m, X[:, -1], qT)
                else:  # the loop settles it after T: it pays for what is left to settle
                    vib = vib + objective.terminal * (_energy_left(m, X[:, -1], qT)
                                                      + ca.sumsqr(held))
            elif i == 0 or not rest_end:
                if not rest_end:  # a moving end: its joints and their rates
                    ledger.add(f"joints at T of {m.name}", Sx[:nj] * (X[:nj, -1] - qsT) == 0,
                               [1.0])
                    ledger.add(f"joint rates at T of {m.name}",
                               Sx[n:n + nj] * (X[n:n + nj, -1] - qdsT) == 0, [1.0])
                elif limits.residual_energy is not None:  # near rest: what rings on, bounded
                    ledger.add(f"joints at T of {m.name}", Sx[:nj] * (X[:nj, -1] - qsT) == 0,
                               [1.0])
                    ledger.add(f"residual energy of {m.name}",
                               _energy_left(m, X[:, -1], qT) <= limits.residual_energy, [1.0])
                else:
                    vib = vib + self._rest(ledger, m, X, Sx, qT, rest, away)
            else:
                # one open-loop input cannot bring arms of different inertia to rest at the
                # same joint values (J1 qdd = J2 qdd' = tau has no common solution), so only
                # the first (nominal) model must end at rest; the others pay for what is left
                vib = vib + objective.terminal * _energy_left(m, X[:, -1], qT)
            for (Z, Uz), where in zip(grid.points, grid.where):
                _path_constraints(ledger, m, Z, Uz, limits, self.constraints, where)
            for term in objective.terms:
                f = term.function(m)
                if term.at == "path":
                    value = grid.integrate(lambda Z, Uz, f=f: ca.sum1(
                        f.map(Z.shape[1])(Z[:n, :], Z[n:, :], Uz) ** 2))
                else:
                    value = ca.sumsqr(f(X[:n, -1], X[n:, -1], Ui[:, -1]))
                user = user + term.weight * value / len(models)
            cases.append(_Case(m, X, q0, qT, tau0, tauT, Ui))
            vib_terms.append(vib)
            at = _guess(m, guess, i, q0, qT, tau0, tauT, T0, N)
            grid.set_initial(at, T0)
            tau_guess = at(np.linspace(0, T0, N + 1)[:-1] + 0.5 * T0 / N, np.arange(N))[3]
            opti.set_initial(Uv, tau_guess / tau_max[:, None])
            if self.closed_loop:
                opti.set_initial(Uiv, np.repeat(tau_guess / tau_max[:, None], Ui.shape[1] // N,
                                                axis=1))
        if self.closed_loop:
            opti.set_initial(hold, cases[0].tauT)
        if self.robust == "worst" and len(vib_terms) > 1:
            vib = opti.variable()  # epigraph of the worst vibration
            ledger.add("worst-case epigraph", ca.vertcat(*vib_terms) <= vib)
            opti.set_initial(vib, 0.0)
        else:
            vib = sum(vib_terms) / len(vib_terms)
        J = objective.effort * ca.sumsqr(U / tau_max[:, None]) * h + objective.vibration * vib \
            + user
        if objective.smoothness:
            steps = ca.horzcat(U[:, 0] - cases[0].tau0, ca.diff(U, 1, 1), hold - U[:, -1])
            J = J + objective.smoothness * ca.sumsqr(steps / tau_max[:, None]) / h
        if free_T:
            J = J + objective.time * Tv
        opti.minimize(J)
        return _NLP(opti, cases, U, hold, Tv, J, heavy, N, free_T, fractions, ledger, away)

    def _rest(self, ledger, m, X, Sx, qT, rest, away):
        """Rest at T of model ``m`` (:func:`_rest_at_end`), its modes within the band or, with
        ``rest="penalty"``, at the price of their energy left: the term it adds to the model's
        vibration (zero with the band; in the objective it is weighed by
        ``objective.vibration`` as the vibration is). ``away`` collects the modes' distance
        from rest in units of the band with their labels (``model: label`` when several
        models must rest)."""
        n = m.nq
        e = Sx * (X[:, -1] - np.concatenate([qT, np.zeros(n)]))
        modes, labels = _rest_at_end(ledger, m, e, band=rest == "band")
        if modes is not None:
            if len(self.models) > 1:
                labels = [f"{m.name}: {label}" for label in labels]
            away.append((modes * (DYNAMIC_RANGE / REST_BAND), labels))
        return self.objective.terminal * _energy_left(m, X[:, -1], qT) if rest == "penalty" \
            else 0

    def _close_loop(self, ledger, law, nc, grid, Ui, ref, ff, h, N, xc0, fractions):
        """Make the input Ui of one model's grid the law following the reference node states
        ``ref`` (2n x N+1) with the feedforward ``ff`` (nj x N) as the reference's input: at
        the interval starts with its states by forward Euler (``fractions`` None: sampled), or
        at the collocation points ``fractions`` with its states collocated (continuous).
        Returns the controller's states at the nodes (nc x N+1, from ``xc0``)."""
        opti = ledger.opti
        X = grid.X
        n2 = X.shape[0]
        n, nj = n2 // 2, Ui.shape[0]
        if nc:
            Xcv = opti.variable(nc, N + 1)
            Xc = 1e-2 * Xcv  # integrals of joint errors: rad s, about 1e-2
            opti.set_initial(Xcv, np.repeat(xc0[:, None] / 1e-2, N + 1, axis=1))
            ledger.add("controller's start state", Xc[:, 0] == xc0, [0.0])
        else:
            Xc = ca.MX.zeros(0, N + 1)
        t = ca.linspace(ca.MX(0), h * N, N + 1).T if isinstance(h, ca.MX) else \
            ca.DM(np.linspace(0, h * N, N + 1)).T
        # rows in units of the input bounds (the law's gains reach 1e4 N m/rad)
        scale = ca.DM(1.0 / np.asarray(self.limits.tau, float))
        if fractions is None:  # sampled: the law at the interval starts, held
            u, xcd = law.map(N)(t[:, :N], X[:, :N], Xc[:, :N], ref[:nj, :N], ref[n:n + nj, :N],
                                ff, ref[:, :N])
            ledger.add("feedback law", ca.diag(scale) @ (Ui - u) == 0, np.arange(N) / N)
            if nc:
                ledger.add("controller's states", (Xc[:, 1:] - Xc[:, :N] - h * xcd) / 1e-2 == 0,
                           np.arange(1, N + 1) / N)
            return Xc
        d = len(fractions)  # continuous: the law at every collocation point
        k, s = law_points(N, fractions)
        r = hermite(ref, n, k, s, h)
        if nc:
            Xcpv = opti.variable(nc, N * d)
            opti.set_initial(Xcpv, np.repeat(xc0[:, None] / 1e-2, N * d, axis=1))
            Xcp = 1e-2 * Xcpv
        else:
            Xcp = ca.MX.zeros(0, N * d)
        u, xcd = law.map(N * d)(t[:, k.tolist()] + h * ca.DM(s).T, grid.X_points, Xcp,
                                r[:nj, :], r[n:n + nj, :], ff[:, k.tolist()], r)
        ledger.add("feedback law", ca.diag(scale) @ (Ui - u) == 0, (k + s) / N)
        if nc:
            grid.collocate(Xcv, Xcpv, xcd / 1e-2, "collocation of the controller's states")
        return Xc

    def sampled_spectral_radius(self, h):
        """The largest spectral radius, over the models, of each closed loop sampled every h
        seconds (the law's Jacobians at the target's static equilibrium, the model's exact
        zero-order-hold discretisation there): 1 or more and the loop the NLP would be
        asked to follow diverges."""
        from ..modeling.linearize import discretize, linearize

        worst = 0.0
        for m, law, ctrl in zip(self.models, self._laws, self.feedback):
            n, nj, nc = m.nq, m.ntau, ctrl.n_states
            at_end = m.rest(self.target[0])
            q, u = at_end.q, at_end.tau
            sys = linearize(m, q, tau=u)
            Ad, Bd = discretize(sys.A, sys.B, h)
            x, xc = ca.MX.sym("x", 2 * n), ca.MX.sym("xc", nc)
            x_eq = np.concatenate([q, np.zeros(n)])
            out = law(self.T or 0.0, x, xc, q[:nj], np.zeros(nj), u, x_eq)
            jac = ca.Function("law_jacobians", [x, xc], [ca.jacobian(out[0], x), ca.jacobian(out[0], xc),
                                               ca.jacobian(out[1], x), ca.jacobian(out[1], xc)])
            Lx, Lc, Gx, Gc = (np.array(v) for v in jac(x_eq, np.zeros(nc)))
            F = np.block([[Ad + Bd @ Lx, Bd @ Lc], [h * Gx, np.eye(nc) + h * Gc]])
            worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(F)))))
        return worst

    def trajectory(self, nlp, solved):
        """The :class:`~flexarm.Trajectory` of a solve: the values ``solved.value`` gives (IPOPT's
        solution, or its last iterate) of the NLP record ``nlp`` that :meth:`build` made;
        ``status`` ``"ok"`` only when IPOPT reported Solve_Succeeded."""
        get, N = solved.value, nlp.N
        Tval = float(get(nlp.T)) if nlp.free_T else float(self.T)
        nj = self.models[0].ntau
        nodes = np.linspace(0, Tval, N + 1)
        applied_t = np.zeros(0)
        if self.closed_loop:
            applied_t = nodes[:-1] if nlp.fractions is None else \
                np.add(*law_points(N, nlp.fractions)) * Tval / N
        qs, qds, applied = [], [], []
        for c in nlp.cases:
            Xv = np.array(get(c.X))
            qs.append(Xv[: c.model.nq].T)
            qds.append(Xv[c.model.nq:].T)
            applied.append(np.array(get(c.U)).reshape(nj, -1).T)
        one = len(qs) == 1
        stats = solved.stats
        hold = nlp.hold if isinstance(nlp.hold, ca.DM) else get(nlp.hold)
        return Trajectory(
            t=nodes, q=qs[0] if one else qs, qd=qds[0] if one else qds,
            tau=np.array(get(nlp.U)).reshape(nj, N).T, tau_hold=np.array(hold).ravel(), T=Tval,
            status="ok" if solved.converged else "not_converged", message=solved.message,
            solve_s=solved.solve_s, iterations=solved.iterations,
            objective=float(get(nlp.J)),
            stats={k: stats[k] for k in stats if k in ("return_status", "iter_count", "success")
                   or k.startswith(("t_wall_nlp", "n_call_nlp"))},
            models=[m.name for m in self.models], targets=[c.qT for c in nlp.cases],
            closed_loop=self.closed_loop, applied=applied if self.closed_loop else [],
            applied_t=applied_t, loop=self.loop if self.closed_loop else "",
            metadata={"end_rest": self.end_rest} if self.closed_loop else {})


@dataclass
class _Case:
    """One model of a transcribed problem: the model, its node states X (2n x N+1), its rest
    states and holding inputs at the start (q0, tau0) and the target (qT, tauT), and the
    input the drives apply to it (U: the feedforward, or the law's output in closed loop)."""

    model: object
    X: object
    q0: np.ndarray
    qT: np.ndarray
    tau0: np.ndarray
    tauT: np.ndarray
    U: object


@dataclass
class _NLP:
    """A transcribed problem (:meth:`PTPProblem.build`): the Opti problem, a :class:`_Case`
    per model, the feedforward U (nj x N), the input held after T, the horizon (a number or
    the Opti variable), the objective J, the residuals recorded for the point-by-point
    derivatives (None: CasADi's own), N, whether T is free and where a continuous law acts."""

    opti: object
    cases: list
    U: object
    hold: object
    T: object
    J: object
    heavy: object
    N: int
    free_T: bool
    fractions: object = None
    ledger: object = None
    away: list = None  # (modes at T from rest in units of the band, their labels) per model


def transcription_method(transcription, N):
    """The transcription of :func:`optimize_ptp`: a name (``"collocation"``,
    ``"multiple_shooting"``) or a method object, with ``N`` intervals."""
    if isinstance(transcription, Transcription):
        return replace(transcription, N=N)
    named = {"collocation": Collocation, "multiple_shooting": MultipleShooting}
    if transcription not in named:
        raise OptimizationError(f"transcription must be 'collocation' or 'multiple_shooting' "
                                f"(or a Collocation / MultipleShooting), not {transcription!r}.")
    return named[transcription](N=N)


def optimize_ptp(model, start, target, T=1.5, N=50, objective=None, limits=None,
                 transcription="collocation", cases=None, models=None, robust="mean",
                 ipopt_options=None, derivatives="pointwise", warm_start=None, progress=False,
                 verbose=False, constraints=None, feedback=None, loop="sampled",
                 end_rest="nominal", ladder=True):
    """Optimise the joint inputs of a manoeuvre on the full flexible model: a thin wrapper of
    :class:`PTPProblem` and :meth:`PTPProblem.solve`.

    Parameters
    ----------
    model : flexarm.Model
    start, target : array_like or dict
        As for :class:`PTPProblem` (joint values: rest at the static equilibrium).
    T : float or None
        Horizon, s; ``None`` makes it free within ``limits.T``.
    N : int
        Intervals of piecewise-constant input.
    objective : Objective, optional
    limits : Limits, optional
    transcription : "collocation", "multiple_shooting", Collocation or MultipleShooting
        A name (``Collocation(N)``, ``MultipleShooting(N)``) or a method object (its ``N``
        replaced by this ``N``).
    cases : list of dict, optional
        Robust design: copies of ``model`` with these overrides each, as for
        :func:`flexarm.sweep` (e.g. ``[{"payload.offset": [0, -0.07, 0]}, ...]``).
    models : list of Model, optional
        The same with the models given directly (``cases`` and ``models`` exclusive).
    robust : {"mean", "worst"}
    ipopt_options : dict, optional
    derivatives : {"pointwise", "casadi"}
    warm_start : Trajectory, optional
        The initial guess (see :meth:`PTPProblem.solve`).
    progress, verbose : bool
    constraints : list of PathConstraint, optional
    feedback : Controller or list of Controller, optional
        A closed-loop design (see :class:`PTPProblem`).
    loop : {"sampled", "continuous"}
        How the feedback acts inside the NLP (see :class:`PTPProblem`).
    end_rest : {"nominal", "held", "all"}
        What a closed-loop design asks of the further models at T (see :class:`PTPProblem`).
    ladder : bool
        Try the ladder of :meth:`PTPProblem.solve` when the solve fails or stalls.

    Returns
    -------
    Trajectory
    """
    if cases is not None and models is not None:
        raise OptimizationError("give the robust design's cases or its models, not both.")
    if cases is not None:
        models = [model.with_overrides(c) for c in cases]
    models = list(models) if models else [model]
    problem = PTPProblem(models, start, target, "free" if T is None else T, objective, limits,
                         constraints, robust, feedback, end_rest=end_rest, loop=loop)
    return problem.solve(transcription_method(transcription, N), guess=warm_start,
                         ipopt_options=ipopt_options, derivatives=derivatives, progress=progress,
                         verbose=verbose, ladder=ladder)



def _path_constraints(ledger, m, Z, Uz, limits, constraints, where):
    """Rate, stroke, tip and the user's bounds at the columns of Z (states), Uz (inputs), the
    columns at the fractions ``where`` of the horizon."""
    opti = ledger.opti
    n, nj = m.nq, m.ntau
    rate = np.asarray(limits.speed, float)
    # each bound in units of its own size (order one, whatever the joint's units)
    for j in range(nj):
        ledger.add(f"rate bound of {m.joint_names[j]}",
                   opti.bounded(-1.0, Z[n + j, :] / rate[j], 1.0), where)
    for j, L in m.chain.prismatic:
        ledger.add(f"stroke of {m.joint_names[j]}",
                   opti.bounded(limits.stroke_margin / L, Z[j, :] / L,
                                1.0 - limits.stroke_margin / L), where)
    if limits.tip is not None:
        g = tip_indices(m)
        for k in ("u", "v"):
            if g[k]:
                tip = sum(Z[i, :] for i in g[k])
                ledger.add(f"tip bound ({k})", opti.bounded(-1.0, tip / limits.tip, 1.0), where)
    for c in constraints:  # the user's, at every point
        values = c.function(m).map(Z.shape[1])(Z[:n, :], Z[n:, :], Uz)
        ledger.add(c.name, opti.bounded(c.lower, values, c.upper), where)


def _vibration_rate(m, Z, objective):
    """u_dot^2 + v_dot^2 + (l_phi phi_dot)^2 of the tip at the columns of Z (a row)."""
    n = m.nq
    u, v, phi = _tip_rates(m, [Z[n + i, :] for i in range(n)])
    out = ca.MX.zeros(1, Z.shape[1])
    for x, w in ((u, 1.0), (v, 1.0), (phi, objective.twist_length**2)):
        if not isinstance(x, int):
            out = out + w * x**2
    return out



def _consistent(previous):
    """The ladder's consistent guess, whatever the previous rung gave."""
    return CONSISTENT


def _same(previous):
    """The ladder's continuation: the previous rung's solution as the guess."""
    return previous


@dataclass
class Rung:
    """One rung of :meth:`PTPProblem.solve`'s ladder: what it tries (for the attempts'
    record), the transcription, where its guess comes from (None: the caller's guess; else
    a function of the previous rung's Trajectory, e.g. returning it), IPOPT's options and
    how the resting model's modes must rest at T (``"band"`` or ``"penalty"``, see
    :meth:`PTPProblem.build`)."""

    what: str
    method: object
    start: object
    options: dict
    rest: str = "band"


#: The guess of the ladder's first rung: :func:`quasi_static_path` (the septic with the
#: modes' quasi-static deflection, its rates and accelerations, and the inputs its inverse
#: dynamics ask).
CONSISTENT = "consistent"


def _guess(m, warm, index, q0, qT, tau0, tauT, T0, N):
    """The initial guess ``at(t, k)``: (q, qd, qdd, tau) at times t in intervals k (arrays
    n x len(t)).

    Without a warm start: a smoothstep from one static equilibrium to the other, sampled at
    the interval starts and held over each interval, rates and accelerations zero, the inputs
    blended from one holding input to the other. (The problem is not convex and the guess
    matters; this one did best of those tried on the paper's PTP.) With one (an
    earlier solution, typically on a coarser grid): its states interpolated linearly in
    (rescaled) time, the accelerations their slopes, its inputs as they were. With
    ``warm`` :data:`CONSISTENT`: :func:`quasi_static_path`."""
    if warm is CONSISTENT:
        path = quasi_static_path(m, q0, qT, T0)
        return lambda t, k: path(t)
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



#: How close to rest at T the modes must end, in units of each mode's peak quasi-static
#: deflection along the move (and of that times its rate): see ``_rest_at_end``.
REST_BAND = 1e-3

#: A mode's scale in units of its peak quasi-static deflection: the optimum's deflection is
#: dynamic (the vibration the move excites and the optimisation then cancels), an order
#: larger than the quasi-static one (a scale of the quasi-static deflection itself put the
#: optimum's variables 10 to 100 off order one and IPOPT took ten times the iterations).
DYNAMIC_RANGE = 10.0


def _rest_at_end(ledger, m, e, band=True):
    """Rest at T at the static equilibrium, ``e`` the scaled end state less it (2n): the
    joints and their rates exactly; each mode and its rate within :data:`REST_BAND` of its
    scale (with ``band`` False only the joints: the caller prices the modes' rest). Returns
    the modes' rows of ``e`` and their labels (None and [] without modes). As equalities the modes' rows are
    (nearly) dependent on the equations of the last interval whenever a mode is (nearly)
    uncontrollable from the inputs: an out-of-plane mode a planar move never excites
    stays at its rest by its own equation, and a mode stiffer
    than the grid resolves sits at the quasi-static deflection of the last input. The
    equality Jacobian then has singular values of 1e-12 and IPOPT regularises and crawls;
    a band a thousandth of each mode's size wide is inactive in those directions."""
    n, nj = m.nq, m.ntau
    joints = list(range(nj)) + list(range(n, n + nj))
    modes = [i for i in range(2 * n) if i not in joints]
    labels = _state_labels(m)
    ledger.add(f"rest at T of {m.name}'s joints", e[joints] == 0, [1.0],
               [labels[i] for i in joints])
    if not modes:
        return None, []
    names = [labels[i] for i in modes]
    if band:
        width = REST_BAND / DYNAMIC_RANGE  # e is in units of the scales
        ledger.add(f"rest at T of {m.name}'s modes",
                   ledger.opti.bounded(-width, e[modes], width), [1.0], names)
    return e[modes], names


def _state_labels(m):
    """The names of the states (2n): the coordinates, then their rates."""
    return list(m.coordinates) + [f"rate of {c}" for c in m.coordinates]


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


def _scales(m, path, T0, N, rate):
    """The scales of the coordinates (3, nq): displacements, rates and accelerations, each
    from the problem's own sizes, so that IPOPT sees numbers of order one.

    Displacements: a joint's move (at least a tenth of a radian, or of its prismatic stroke,
    so that a joint that barely moves is not blown up); a mode's largest deflection along the
    quasi-static path (:func:`quasi_static_path`: the static deflection under gravity plus the
    one the inertial loads of the move ask), floored at 1e-3 of the largest mode's so that a
    mode the move does not excite (an out-of-plane bending of a planar move) keeps a finite
    scale, times :data:`DYNAMIC_RANGE` (the optimum's deflection is dynamic). Rates and
    accelerations: a joint's rate bound and that over a quarter of the horizon; a mode's
    displacement scale times its rate omega_i = sqrt(K_ii / M_ii) (its natural
    frequency at the start), but no faster than the grid resolves (1 / h, h = T / N: over an
    interval an unresolved mode moves to its new quasi-static deflection and no faster), and
    that squared. (Rates of ten and accelerations of a hundred times the displacements put a
    2-kHz mode's rates 1e2 to 1e3 off order one.)"""
    nj = m.ntau
    q = np.asarray(path, float)  # (K, nq): the path's configurations
    qs = np.empty(m.nq)
    span = np.ptp(q[:, :nj], axis=0)
    floor = np.full(nj, 0.1)
    for j, L in m.chain.prismatic:
        floor[j] = 0.1 * L
    qs[:nj] = np.maximum(span, floor)
    fi = list(m.flexible_index)
    if fi:
        peak = np.max(np.abs(q[:, fi]), axis=0)
        top = float(np.max(peak))
        qs[fi] = DYNAMIC_RANGE * np.maximum(peak, 1e-3 * top if top > 0 else 1e-6)
    other = np.setdiff1d(np.arange(nj, m.nq), fi)
    if other.size:
        qs[other] = np.maximum(np.max(np.abs(q[:, other]), axis=0), 1e-6)
    speed = np.full(m.nq, 1.0 / T0)  # rates per unit displacement, 1/s
    speed[:nj] = np.maximum(np.asarray(rate, float) / qs[:nj], 1.0 / T0)
    if fi:
        M = np.diag(np.array(m.dynamics.mass_matrix(q[0])))[fi]
        K = np.diag(np.array(m.dynamics.stiffness(q[0])))[fi]
        omega = np.sqrt(np.maximum(K, 0.0) / M)
        speed[fi] = np.clip(omega, 1.0 / T0, N / T0)
    accel = speed**2
    accel[:nj] = speed[:nj] * 4.0 / T0
    return np.vstack([qs, qs * speed, qs * accel])


def quasi_static_path(m, q0, qT, T0):
    """The dynamically consistent reference of a rest-to-rest move in T0: ``at(t)`` gives
    (q, qd, qdd, tau) at the times t (arrays n x len(t)). The joints follow the septic
    35 s^4 - 84 s^5 + 70 s^6 - 20 s^7 (s = t / T0) from one static equilibrium to the other,
    whose rates, accelerations and jerks vanish at both ends, so that the modes' quasi-static
    deflection (which follows the accelerations) starts and ends at rest at the equilibria
    (the cubic smoothstep's acceleration jumps at the ends, and so would the modes); the
    modes follow the blend of the two
    equilibria corrected by the quasi-static deflection the equations' modal rows then ask
    (one Newton step on them with the stiffness at the start: K_ff dq_f = -r_f), so that the
    inertial loads of the move bend the links as they would if the modes were slow; the
    rates and accelerations are the path's own (central differences of it), and the input is
    what the joint rows then ask (M qdd + c + g: exact for a rigid arm, the modal rows'
    inertia the only residual)."""
    f = m.equations.parametric["implicit"]
    p = np.asarray(m.dynamics.parameter_values, float)
    fi = list(m.flexible_index)
    nj = m.ntau
    K = np.array(m.dynamics.stiffness(q0))[np.ix_(fi, fi)] if fi else None

    def blend(t):  # the septic: rates, accelerations and jerks zero at both ends
        s = np.clip(np.asarray(t, float) / T0, 0.0, 1.0)
        dq = (qT - q0)[:, None]
        sig = 35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7
        dsig = 140 * s**3 * (1 - s)**3
        ddsig = 420 * s**2 * (1 - s)**2 * (1 - 2 * s)
        return q0[:, None] + dq * sig, dq * dsig / T0, dq * ddsig / T0**2

    def shape(t):  # positions only, the modes corrected
        q, qd, qdd = blend(t)
        if fi:
            k = q.shape[1]
            r = np.array(f.map(k)(q, qd, qdd, np.zeros((nj, k)), np.repeat(p[:, None], k, 1)))
            q = q.copy()
            q[fi] -= np.linalg.solve(K, r[fi])
        return q

    def at(t):
        t = np.atleast_1d(np.asarray(t, float))
        eps = 1e-4 * T0
        q, qm, qp = shape(t), shape(t - eps), shape(t + eps)
        qd = (qp - qm) / (2 * eps)
        qdd = (qp - 2 * q + qm) / eps**2
        k = t.size
        r = np.array(f.map(k)(q, qd, qdd, np.zeros((nj, k)), np.repeat(p[:, None], k, 1)))
        return q, qd, qdd, r[:nj]  # tau enters the joint rows as -tau
    return at
