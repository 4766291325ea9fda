"""The solve: IPOPT's options (:func:`ipopt_options`), one run of IPOPT on a built NLP
(:func:`run_ipopt`, a :class:`Solved` record) and the plain-words reasons of a failure
(:func:`explain`)."""

import time
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["MUMPS_PIVTOL", "MUMPS_PIVOT_ORDER", "WARM_START_OPTIONS", "FIRST_MAX_ITER",
           "RELAXED_OPTIONS", "REASONS", "Solved", "Attempt", "ConstraintBlock", "Ledger", "explain", "ipopt_options",
           "most_violated", "describe", "reason", "run_ipopt"]

#: MUMPS's pivot tolerance in the KKT factorisations of closed-loop designs (IPOPT's default
#: 1e-6; "a larger number pivots for stability"). With the default, closed-loop robust
#: designs over 3 to 5 payloads stalled at N = 50 and 100 (the barrier parameter at its
#: floor, the Hessian regularised by up to 1e12 at every step) although their derivatives
#: equal CasADi's AD; with 1e-4 the paper's five payloads converge. Open-loop problems keep
#: the default: with 1e-4 the minimum-time chain of scripts/minimum_time_ptp.py ends at another
#: optimum whose replay misses the joint tolerance.
MUMPS_PIVTOL = 1e-4

#: MUMPS's fill-reducing ordering of the KKT matrix (ICNTL(7)): 6, approximate minimum degree
#: with quasi-dense row detection (QAMD), instead of IPOPT's default 7 (MUMPS chooses). The
#: collocation KKT matrix is block-banded in time with a few dense rows (a free horizon, the
#: holding input of a closed loop), which minimum-degree orderings suit; MUMPS's own choice
#: spent twice the factorisation time on the paper's PTP (N = 100) for the same optimum.
MUMPS_PIVOT_ORDER = 6

#: IPOPT's options for a continuation from a nearby problem's solution: keep the guess (a
#: small barrier parameter, IPOPT's warm-start initialisation) instead of pushing it back into
#: the interior from mu = 0.1. Not for a guess that sits on active bounds (the 8-interval test
#: problem, restarted from its own solution, then does not converge).
WARM_START_OPTIONS = {"ipopt.mu_init": 1e-6, "ipopt.warm_start_init_point": "yes"}

_HINTS = {
    "Infeasible_Problem_Detected": "the limits cannot be met: the horizon is likely too "
                                   "short for the torque and rate bounds",
    "Maximum_Iterations_Exceeded": "IPOPT stopped at its iteration limit",
    "Restoration_Failed": "IPOPT could not restore feasibility: the limits are likely too "
                          "tight for the horizon",
    "Local_Infeasibility": "the limits cannot be met: the horizon is likely too short",
    "Error_In_Step_Computation": "IPOPT's linear systems became singular: the problem is "
                                 "likely degenerate or badly scaled; try another N or T",
    "Solved_To_Acceptable_Level": "IPOPT met only its looser 'acceptable' tolerance",
}


def explain(status):
    """IPOPT's return status with a plain-words reason, e.g. ``"Maximum_Iterations_Exceeded:
    IPOPT stopped at its iteration limit"``."""
    return f"{status}: {_HINTS.get(status, 'IPOPT did not converge')}"


def ipopt_options(verbose=False, closed_loop=False, derivatives=None, extra=None):
    """The options the solve gives CasADi's IPOPT plugin: 500 iterations, tolerance 1e-6, the
    adaptive barrier update, MUMPS's ordering :data:`MUMPS_PIVOT_ORDER`, its larger pivot
    tolerance (:data:`MUMPS_PIVTOL`) for a
    closed-loop design, the point-by-point derivatives when given (a dict of ``jac_g`` and
    ``hess_lag`` Functions), then the caller's ``extra`` over all of these."""
    options = {"ipopt.max_iter": 500, "ipopt.tol": 1e-6,
               "ipopt.print_level": 5 if verbose else 0, "print_time": False,
               "ipopt.sb": "yes", "ipopt.mu_strategy": "adaptive",
               "ipopt.mumps_pivot_order": MUMPS_PIVOT_ORDER}
    if closed_loop:
        options["ipopt.mumps_pivtol"] = MUMPS_PIVTOL
    options.update(derivatives or {})
    options.update(extra or {})
    return options


@dataclass
class Solved:
    """One run of IPOPT: whether it converged (``Solve_Succeeded``), IPOPT's return status,
    the message (the status with its reason when not converged), ``value`` (the solution's,
    or the last iterate's, values of Opti expressions), IPOPT's statistics and the wall time."""

    converged: bool
    return_status: str
    message: str
    value: object
    stats: dict = field(default_factory=dict)
    solve_s: float = 0.0

    @property
    def iterations(self):
        """IPOPT's iteration count (-1 when it reported none)."""
        return int(self.stats.get("iter_count", -1))


@dataclass
class Attempt:
    """One solve of the ladder: what was tried, on how many intervals, IPOPT's iterations,
    the solve's wall time (s), IPOPT's return status and what it means (:func:`reason`)."""

    what: str
    N: int
    iterations: int
    solve_s: float
    return_status: str
    reason: str

    def to_dict(self):
        """The attempt as a JSON-safe dict."""
        return asdict(self)


#: IPOPT's iterations for the first solve when the ladder may follow (a stalled solve hands
#: over to the next rung instead of running to IPOPT's default 500).
FIRST_MAX_ITER = 150

#: The looser tolerances of the ladder's relaxed rung (then tightened from its solution).
RELAXED_OPTIONS = {"ipopt.tol": 1e-3, "ipopt.acceptable_tol": 1e-2, "ipopt.max_iter": 150}


def run_ipopt(opti, options, progress=False):
    """Solve the Opti problem with IPOPT under ``options``; a Ctrl-C during the solve raises
    KeyboardInterrupt (an interrupt, not a failure to converge).

    Parameters
    ----------
    opti : casadi.Opti
    options : dict
        As :func:`ipopt_options` gives them.
    progress : bool
        IPOPT's iterations as a progress bar (tqdm).

    Returns
    -------
    Solved
    """
    from ..runtime.interrupts import raise_if_interrupted, recording

    opti.solver("ipopt", options)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="IPOPT iterations", unit=" it", leave=False)
        opti.callback(lambda i: bar.update(1))
    t0 = time.perf_counter()
    raise_if_interrupted()  # a Ctrl-C that CasADi swallowed during the NLP build
    with recording() as sigint:
        try:
            sol = opti.solve()
            ok, value = True, sol.value
        except RuntimeError:
            ok, value = False, opti.debug.value
    if sigint.interrupted:
        raise KeyboardInterrupt
    solve_s = time.perf_counter() - t0
    if bar is not None:
        bar.close()
        opti.callback()
    stats = opti.stats()
    status = stats.get("return_status", "")
    converged = ok and status == "Solve_Succeeded"
    return Solved(converged, status, status if converged else explain(status), value, stats,
                  solve_s)


#: IPOPT's return statuses by what they mean for the user.
REASONS = {
    "Solve_Succeeded": "converged",
    "Solved_To_Acceptable_Level": "acceptable",
    "Infeasible_Problem_Detected": "infeasible",
    "Local_Infeasibility": "infeasible",
    "Restoration_Failed": "infeasible",
    "Maximum_Iterations_Exceeded": "iteration_limit",
    "Maximum_CpuTime_Exceeded": "iteration_limit",
    "Maximum_WallTime_Exceeded": "iteration_limit",
}


def reason(return_status):
    """What an IPOPT return status means: ``"converged"``, ``"acceptable"`` (only the looser
    tolerance met), ``"infeasible"`` (IPOPT found no point that meets the constraints),
    ``"iteration_limit"`` (it ran out of iterations or time) or ``"numerical"`` (anything
    else: singular linear systems, invalid numbers, a failed step)."""
    return REASONS.get(return_status, "numerical")


@dataclass
class ConstraintBlock:
    """Rows ``start:stop`` of the NLP's constraints, named: ``where`` holds the fraction of
    the horizon of each of their columns (a node or a collocation point), the rows of one
    column consecutive (CasADi stacks a matrix constraint column by column); None when the
    rows have no place in time."""

    name: str
    start: int
    stop: int
    where: object = None
    labels: list = None  # what each row of one column is (e.g. the coordinates' names)


class Ledger:
    """The named blocks of an Opti problem's constraints, for saying which one is violated."""

    def __init__(self, opti):
        self.opti, self.blocks = opti, []
        self.rows = opti.ng  # counted here: Opti's own count rebuilds its problem each time

    def add(self, name, constraint, where=None, labels=None):
        """``opti.subject_to(constraint)``, its rows recorded as the block ``name`` (columns at
        the fractions ``where`` of the horizon; ``labels`` names the rows of one column). A
        constraint adds one row per element of its relation (an equality, an inequality or
        ``opti.bounded``'s double inequality alike)."""
        start = self.rows
        self.opti.subject_to(constraint)
        self.rows += int(constraint.numel())
        self.blocks.append(ConstraintBlock(name, start, self.rows,
                                           None if where is None else np.asarray(where, float),
                                           None if labels is None else list(labels)))

    def locate(self, row):
        """The block holding constraint ``row``, the column of it and the row within that
        column (None outside any block; the column None when the block has no place in
        time)."""
        for b in self.blocks:
            if b.start <= row < b.stop:
                columns = 1 if b.where is None or not len(b.where) else len(b.where)
                per = max((b.stop - b.start) // columns, 1)
                col = min((row - b.start) // per, columns - 1)
                return b, (None if b.where is None or not len(b.where) else col), \
                    (row - b.start) - col * per
        return None, None, None


def most_violated(opti, value, ledger, T):
    """The most violated constraint at the values ``value`` gives (a solution or IPOPT's
    last iterate), as a dict: ``constraint`` (its block's name), ``node`` (the column of the
    block: its node or collocation point, or None), ``time`` (s, or None) and ``violation``
    (in the constraint's own scaled units: every row is of order one by construction, the
    bounds in units of their limits), and ``row`` (what the violated row is within its
    column, e.g. the coordinate whose equation it is, or None)).
    None when nothing is violated."""
    if opti.ng == 0:
        return None
    g = np.array(value(opti.g), float).ravel()
    lb = np.array(value(opti.lbg), float).ravel()
    ub = np.array(value(opti.ubg), float).ravel()
    with np.errstate(invalid="ignore"):
        viol = np.nan_to_num(np.maximum(np.maximum(lb - g, g - ub), 0.0), nan=np.inf)
    row = int(np.argmax(viol))
    if not viol[row] > 0:
        return None
    block, col, within = ledger.locate(row)
    time_s = None if block is None or col is None else float(block.where[col] * T)
    label = None
    if block is not None and block.labels and within is not None and within < len(block.labels):
        label = block.labels[within]
    return {"constraint": block.name if block is not None else "other", "row": label,
            "node": None if col is None else int(col), "time": time_s,
            "violation": float(viol[row])}


def describe(worst):
    """The most violated constraint (:func:`most_violated`'s dict) in plain words, e.g.
    ``"equations of motion of arm (row of phi) at t = 0.27 s, by 0.031"``."""
    what = worst["constraint"]
    if worst.get("row"):
        what += f" ({worst['row']})"
    if worst.get("time") is not None:
        what += f" at t = {worst['time']:.4g} s"
    return f"{what}, by {worst['violation']:.3g}"
