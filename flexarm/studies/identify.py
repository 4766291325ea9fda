"""Identification of model parameters from a measured manoeuvre.

A record (time, the encoders, the applied inputs and any named sensors of
:class:`flexarm.Outputs`) is fitted by weighted least squares over the parameters asked for,
any numeric key of the model (``payload.mass``, ``payload.offset.x``, ``link3.E``,
``joints.damping.0``: the names of ``model.parameter_vector``, which are already CasADi
symbols of the equations, so every derivative is exact).

Method: multiple shooting with a node at every sample. The states at the samples are unknowns
beside the parameters; each sample interval is integrated by one Radau IIA collocation
element (degree 3 by default, order 5: stiffly accurate for the kHz torsion) on the implicit
equations M(q) qdd = rhs(q, qd, tau, p) with the accelerations as variables (no M^-1), the
recorded input held over the interval (zero-order hold, as a digital drive applies it; or
linear between samples). The gaps between the nodes are constraints. The unknowns are
scaled by the sizes of a replay of the record (:func:`~flexarm.studies.identify.tracking_replay`:
the model driven by the recorded inputs plus a soft PD holding its joints to the encoders),
which is also where the states start (``start="record"`` starts on the record itself: the
encoders, their rates by differences, the tip fields where they are measured); the
parameters start on the model's own values.

The solver is Levenberg-Marquardt on the condensed Gauss-Newton model (Bock's multiple
shooting): at each iterate one sparse factorisation of the constraints' Jacobian in the
dependent unknowns (every node and collocation state) gives their linear response to the
free ones (the parameters and the start state), so the step is a small dense least-squares
problem and the nodes follow it with the linearised constraints. The damping is Marquardt's
(invariant to the unknowns' units) and follows the ratio of the actual to the predicted
decrease; the fit has converged when a step moves no parameter by more than ``tol`` of its
standard error.

Globalisation: the horizon grows. An arm replaying its recorded inputs open loop is unstable
where gravity loads a joint (on the paper's arm a payload some tens of percent off lets the
shoulder fall by radians within a 3-s record), so the residuals of a whole
record are far from quadratic in the parameters away from the truth: fitted from the model
file's payload, both a whole-record fit and this one's first steps stall or diverge. Over a
short record the drift stays small and the fit is nearly linear. The first stage fits the
first fifteenth of the record (at least 50 samples), each further stage three times as much
from the previous estimates (re-weighted by their residuals) and a replay of the model that
carries them, the last stage the whole record.

The payload's offsets show why a start far off is hard: they set its inertia about the
link's axis, m (x^2 + y^2) + I_zz, and with it the first torsion frequency, quadratic in the
offsets with zero slope at a centred start, so the information there is nearly singular
and the sign of an offset is told only by the gravity and coupling terms
that are linear in it.

Standard errors: at the optimum the constraints fix every node state given the start state
x0 and the parameters; the residuals' Jacobian reduced to those free unknowns, J_r, gives
Cov = s^2 (J_r^T W J_r)^-1 with s^2 the weighted residual variance (sum of squares over the
degrees of freedom). The data cannot tell a parameter when that information matrix is
near-singular, when two estimates correlate above :data:`MAX_CORRELATION`, or when a standard
error exceeds its estimate: ``status`` then says which in one sentence.
"""

import math
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..errors import IdentificationError
from ..modeling.outputs import Outputs
from ..runtime.codegen import compile_function, compiler
from ..runtime.io import atomic_path, check_writable_dir, dumps_json, ensure_dir, versions, \
    write_text_atomic
from .measured import Record, read_record

__all__ = ["identify", "Identification", "overrides_for",
           "tracking_replay", "HOLDS", "MAX_CORRELATION",
           "CONDITION_LIMIT", "NO_INFORMATION", "IdentificationError"]

#: How the recorded inputs act between samples.
HOLDS = ("zoh", "linear")
#: Above this correlation two estimates are reported as not told apart.
MAX_CORRELATION = 0.99
#: Above this condition number of the column-scaled information matrix it is near-singular.
CONDITION_LIMIT = 1e10
#: Above this condition number at the start a parameter has no information at all: not fitted.
NO_INFORMATION = 1e14
#: From this many collocation points the per-point residual and Jacobian are compiled.
COMPILE_FROM_POINTS = 200
# keys whose values must stay positive (a default lower bound of 0)
_POSITIVE = ("mass", "inertia", "E", "G", "density", "damping", "drive_inertia",
             "structural_damping", "shear_factor", "gravity")


def _parameters(model, estimate, bounds):
    names, values = model.parameter_vector
    if isinstance(estimate, str):
        estimate = [estimate]
    keys = list(estimate or [])
    if not keys:
        raise IdentificationError("give at least one parameter to estimate.")
    for k in keys:
        if k not in names:
            raise IdentificationError(f"{k!r} is not a numeric parameter of {model.name}; its "
                                      f"parameters are {', '.join(names)}.")
    if len(set(keys)) != len(keys):
        raise IdentificationError(f"a parameter is asked for twice in {', '.join(keys)}.")
    bounds = dict(bounds or {})
    for k in bounds:
        if k not in keys:
            raise IdentificationError(f"bounds name {k!r}, which is not estimated "
                                      f"({', '.join(keys)}).")
    lo, hi = [], []
    for k in keys:
        leaf = k.split(".")[1] if k.count(".") else k
        default = (0.0, math.inf) if leaf in _POSITIVE else (-math.inf, math.inf)
        b = bounds.get(k, default)
        try:
            a, c = (float(b[0]), float(b[1]))
        except (TypeError, ValueError, IndexError):
            raise IdentificationError(f"the bounds of {k} must be (low, high), got {b!r}.") \
                from None
        if math.isnan(a) or math.isnan(c) or not a < c:
            raise IdentificationError(f"the bounds of {k} must have low < high, got ({a:g}, "
                                      f"{c:g}).")
        v = values[names.index(k)]
        if not a <= v <= c:
            raise IdentificationError(f"the model's value {v:g} of {k} lies outside its bounds "
                                      f"({a:g}, {c:g}).")
        lo.append(a)
        hi.append(c)
    start = np.array([values[names.index(k)] for k in keys])
    scale = np.abs(start)
    for i, k in enumerate(keys):
        if scale[i] == 0:
            width = hi[i] - lo[i]
            scale[i] = 0.5 * width if math.isfinite(width) else 1e-2
    return keys, start, scale, np.array(lo), np.array(hi)


def overrides_for(model, estimates):
    """Model overrides (dotted keys of the model file) that set parameter values.

    Parameters
    ----------
    model : flexarm.Model
    estimates : dict
        {parameter key: value}, keys as in ``model.parameter_vector``
        (``joints.damping.0`` becomes an override of the list ``joints.damping``).

    Returns
    -------
    dict
    """
    out = {}
    joints = model.chain.spec["joints"]
    for key, value in estimates.items():
        parts = key.split(".")
        if parts[0] == "joints" and len(parts) == 3 and parts[2].isdigit():
            field_ = f"joints.{parts[1]}"
            current = out.get(field_, list(joints[parts[1]]))
            current[int(parts[2])] = float(value)
            out[field_] = current
        else:
            out[key] = float(value)
    return out


# ---------------------------------------------------------------------------- the result
@dataclass
class Identification:
    """The result of :func:`identify`.

    Attributes
    ----------
    estimates, std : dict
        {parameter key: value}, {parameter key: standard error} (SI units).
    correlation : ndarray (n_p, n_p)
        Correlation of the estimates, in the order of ``keys``.
    keys : list of str
    start : dict
        The values the fit started from (the model's).
    residual_rms : dict
        {sensor label: RMS of measured minus fitted}.
    status : str
        ``"ok"`` or one sentence: why the estimates are not to be trusted.
    iterations : int
        Levenberg-Marquardt iterations over every stage.
    solve_s : float
        Wall time of the fit (building, solving and the covariance).
    model : flexarm.Model
        The model with the estimates applied (``with_overrides``).
    t : ndarray
    measured, fitted : dict of ndarray
        The sensor histories by label.
    states : ndarray (N, 2 nq)
        The fitted states at the samples.
    weights : dict
        {sensor label: weight} of the last pass (the inverse noise level).
    info : dict
        Method, hold, degree, the stages, condition number, degrees of freedom, the
        solver's last message, the time spent building, replaying and solving.
    """

    estimates: dict
    std: dict
    correlation: np.ndarray
    keys: list
    start: dict
    residual_rms: dict
    status: str
    iterations: int
    solve_s: float
    model: object
    t: np.ndarray
    measured: dict
    fitted: dict
    states: np.ndarray
    weights: dict
    info: dict = field(default_factory=dict)

    def summary(self):
        """The JSON-ready scalars: status, estimates, std, correlation, residual RMS,
        iterations, solve time, start values and the method's details."""
        return {"status": self.status, "estimates": self.estimates, "std": self.std,
                "correlation": self.correlation.tolist(), "keys": self.keys,
                "start": self.start, "residual_rms": self.residual_rms,
                "iterations": self.iterations, "solve_s": self.solve_s,
                "weights": self.weights, "info": self.info}

    def save(self, folder):
        """Write ``identification.json`` (the summary, the model and its parameters, the
        versions), ``histories.npz`` (t, the measured and fitted sensors, the states) and
        ``fit.png`` (measured against fitted, labelled by the model's names and units).

        Returns
        -------
        dict
            {"json": path, "npz": path, "png": path}.
        """
        folder = ensure_dir(check_writable_dir(folder))
        record = self.summary()
        record.update({"model": self.model.name, "model_file": str(self.model.path),
                       "overrides": self.model.overrides,
                       "parameters": self.model.parameters, "versions": versions()})
        paths = {"json": folder / "identification.json", "npz": folder / "histories.npz",
                 "png": folder / "fit.png"}
        write_text_atomic(paths["json"], dumps_json(record, indent=2))
        arrays = {"t": self.t, "states": self.states}
        arrays.update({f"measured_{k}": v for k, v in self.measured.items()})
        arrays.update({f"fitted_{k}": v for k, v in self.fitted.items()})
        with atomic_path(paths["npz"]) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        self._figure(paths["png"])
        return {k: str(v) for k, v in paths.items()}

    def _figure(self, path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        outputs = Outputs(self.model)
        labels = list(self.measured)
        unit_of = {}
        for name in outputs.names:
            for lab in outputs.labels([name]):
                unit_of[lab] = outputs.unit(name)
        fig, axes = plt.subplots(len(labels), 1, figsize=(8, 1.9 * len(labels) + 0.8),
                                 sharex=True, squeeze=False)
        for ax, lab in zip(axes[:, 0], labels):
            ax.plot(self.t, self.measured[lab], ".", ms=2, color="0.55", label="measured")
            ax.plot(self.t, self.fitted[lab], "-", lw=1.0, color="C0", label="fitted")
            ax.set_ylabel(f"{lab} [{unit_of.get(lab, '')}]")
            ax.grid(alpha=0.3)
        axes[0, 0].legend(loc="best", fontsize=8)
        axes[-1, 0].set_xlabel("t [s]")
        text = ", ".join(f"{k} = {self.estimates[k]:.5g} ± {self.std[k]:.2g}" for k in self.keys)
        fig.suptitle(f"{self.model.name}: {text}\n{self.status}", fontsize=9)
        fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        plt.close(fig)


# ---------------------------------------------------------------------------- the NLP
def _noise_level(y):
    """The noise level of a sampled signal from its second differences (robust: the median
    absolute deviation), floored relative to the signal's range so that a noiseless column
    still gets a finite weight."""
    d2 = np.diff(y, 2)
    sigma = 1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0) if d2.size else 0.0
    floor = 1e-6 * max(float(np.ptp(y)), float(np.max(np.abs(y))), 1e-12)
    return max(sigma, floor)


def _state_scales(model):
    """Scales of the unknowns: joints 1, modal deflections 1e-3 m, twists 1e-4 rad; rates
    x10, accelerations x100 (as the optimisation scales them)."""
    from ..modeling.outputs import tip_indices

    qs = np.ones(model.nq)
    qs[model.flexible_index] = 1e-3
    qs[tip_indices(model)["phi"]] = 1e-4
    return qs


class _Problem:
    """The multiple-shooting NLP of one record (module notes)."""

    def __init__(self, model, rec, keys, p_scale, degree, hold, state_scale=None):
        self.model, self.rec, self.keys = model, rec, keys
        n, nj = model.nq, model.ntau
        N = rec.t.size
        K = N - 1
        d = degree
        eq = model.equations
        names, values = model.parameter_vector
        npar = len(keys)
        index = [names.index(k) for k in keys]
        theta = ca.MX.sym("theta", npar)  # scaled: p_k = p_scale * theta
        entries = [ca.MX(v) for v in values]
        for j, i in enumerate(index):
            entries[i] = p_scale[j] * theta[j]
        p = ca.vertcat(*entries)
        if state_scale is None:
            qs = _state_scales(model)
            state_scale = (qs, 10 * qs, 100 * qs)
        S = np.concatenate([state_scale[0], state_scale[1]])
        self.S, self.acc_scale = S, np.asarray(state_scale[2], float)
        x0 = ca.MX.sym("x0", 2 * n)
        Xc = ca.MX.sym("Xc", 2 * n, K * d)
        Av = ca.MX.sym("A", n, K * d)
        w = ca.vertcat(theta, x0, ca.vec(Xc), ca.vec(Av))
        self.sizes = (npar, 2 * n, 2 * n * K * d, n * K * d)
        Sd = ca.DM(S)
        X0 = Sd * x0
        XC = ca.repmat(Sd, 1, K * d) * Xc
        A = ca.repmat(ca.DM(self.acc_scale), 1, K * d) * Av
        nodes = ca.horzcat(X0, XC[:, d - 1::d])  # Radau: the last point is the next node
        tau_pts, C, D, _ = _radau(d)
        h = ca.DM(np.diff(rec.t)).T  # 1 x K
        # inputs at the points
        U = rec.tau.T  # nj x N
        cols = []
        for j in range(d):
            if hold == "zoh":
                cols.append(U[:, :-1])
            else:
                cols.append(U[:, :-1] + tau_pts[j + 1] * (U[:, 1:] - U[:, :-1]))
        Upts = np.empty((nj, K * d))
        for j in range(d):
            Upts[:, j::d] = cols[j]
        # the implicit equations at the points, with their Jacobian point by point
        # (z = (q, qd, qdd) of each point and the estimated parameters)
        Kd = K * d
        point, point_jac = _point_functions(eq, tuple(index),
                                            Kd >= COMPILE_FROM_POINTS and compiler() is not None)
        Zpts = ca.vertcat(XC[:n, :], XC[n:, :], A)  # 3n x Kd, linear in w
        Ppts = ca.repmat(p, 1, Kd)
        raw = point.map(Kd)(Zpts, ca.DM(Upts), Ppts)
        Jpts = point_jac.map(Kd, "thread", 2)(Zpts, ca.DM(Upts), Ppts)  # n x Kd (3n + npar)
        q_start = np.zeros(n)
        q_start[:nj] = [rec.columns[c][0] if c in rec.columns else 0.0 for c in model.joint_names]
        for jj, L in model.chain.prismatic:
            if not 0 < q_start[jj] < L:
                q_start[jj] = 0.5 * L
        Mq = np.abs(np.array(model.dynamics.mass_matrix(q_start)))
        row_scale = 1.0 / np.max(Mq * self.acc_scale[None, :], axis=1)
        g_imp = ca.vec(ca.diag(ca.DM(row_scale)) @ raw)
        # its Jacobian with respect to w: row n k + i of point k; the columns of z_k are the
        # point's own variables (scaled), those of theta shared
        off_xc = npar + 2 * n
        off_a = off_xc + 2 * n * Kd
        ncol = 3 * n + npar
        rows, cols, factors = [], [], []
        for c in range(ncol):
            if c < 2 * n:
                col = off_xc + 2 * n * np.arange(Kd) + c
                fac = S[c]
            elif c < 3 * n:
                col = off_a + n * np.arange(Kd) + (c - 2 * n)
                fac = self.acc_scale[c - 2 * n]
            else:
                col = np.full(Kd, c - 3 * n)
                fac = p_scale[c - 3 * n]
            for i in range(n):
                rows.append(n * np.arange(Kd) + i)
                cols.append(col)
                factors.append(np.full(Kd, fac * row_scale[i]))
        rows, cols, factors = (np.concatenate(v) for v in (rows, cols, factors))
        # the entries of Jpts in the same order: entry (i, k (3n + npar) + c)
        src = []
        for c in range(ncol):
            for i in range(n):
                src.append(i + n * (np.arange(Kd) * ncol + c))
        src = np.concatenate(src)
        nw_total = off_a + n * Kd
        order = ca.DM.triplet(rows.tolist(), cols.tolist(),
                              ca.DM(np.arange(rows.size, dtype=float) + 1), n * Kd, nw_total)
        sparsity = order.sparsity()
        perm = (np.array(order.nonzeros()) - 1).astype(int)
        J_imp = ca.sparsity_cast(ca.vec(Jpts)[src[perm].tolist()] * ca.DM(factors[perm]),
                                 sparsity)
        g = [g_imp]
        # collocation: sum_r C[r, j] z_r = h_k (qd, qdd) at point j, in scaled units
        rates = ca.vertcat(XC[n:, :], A)
        Z0 = nodes[:, :-1]
        for j in range(1, d + 1):
            lhs = C[0, j] * Z0
            for r in range(1, d + 1):
                lhs = lhs + C[r, j] * XC[:, r - 1::d]
            rhs = ca.repmat(h, 2 * n, 1) * rates[:, j - 1::d]
            g.append(ca.vec(ca.diag(ca.DM(1.0 / S)) @ (lhs - rhs)))
        g_lin = ca.vertcat(*g[1:])
        self.g = ca.vertcat(*g)
        # the sensors at the nodes (qdd at a node: the last point of the interval before)
        s = eq.symbols
        outputs = Outputs(model)
        self.labels = outputs.labels(rec.sensors)
        y_expr = outputs.expression(rec.sensors, s["q"], s["qd"], s["qdd"])
        yfun = ca.Function("y", [s["q"], s["qd"], s["qdd"], s["p"]], [y_expr])
        self.needs_acc = outputs.needs_acceleration(rec.sensors)
        acc_nodes = ca.horzcat(A[:, 0], A[:, d - 1::d])
        Y = yfun.map(N)(nodes[:n, :], nodes[n:, :], acc_nodes, ca.repmat(p, 1, N))
        self.Ymeas = np.vstack([rec.columns[lab] for lab in self.labels])
        self.mask = np.ones_like(self.Ymeas)
        if self.needs_acc:  # the acceleration at the first sample has no interval before it
            acc_rows = [i for i, lab in enumerate(self.labels)
                        if outputs.needs_acceleration([_name_of(outputs, rec.sensors, lab)])]
            self.mask[acc_rows, 0] = 0.0
        self.weight = ca.MX.sym("weight", len(self.labels))
        E = (Y - ca.DM(self.Ymeas)) * ca.repmat(self.weight, 1, N) * ca.DM(self.mask)
        self.e = ca.vec(E)
        self.nres = int(self.mask.sum())
        self.w, self.theta = w, theta
        Je = ca.jacobian(self.e, w)
        self.fun_e = ca.Function("e", [w, self.weight], [self.e, Je])
        lin = ca.Function("lin", [w], [ca.jacobian(g_lin, w)])
        J_lin = lin(ca.DM.zeros(w.shape[0]))  # the collocation equations are linear
        J_g = ca.vertcat(J_imp, ca.MX(J_lin))
        self.fun_g = ca.Function("jac_g", [w], [J_g])
        self.jac_g = ca.Function("jac_g", [w, self.weight], [self.g, J_g], ["x", "p"],
                                 ["g", "jac_g_x"])
        self.fun_y = ca.Function("Y", [w], [Y, nodes])
        self.fun_gval = ca.Function("g", [w], [self.g])
        self.N, self.K, self.d, self.n = N, K, d, n

    def guess(self, p0_scaled, start="replay"):
        """The unknowns' start. ``"replay"``: the states of :func:`~flexarm.studies.identify.tracking_replay` (the model
        driven by the recorded inputs, its joints held to the encoders by a soft PD): a
        motion of the model itself, so the stiff modes start consistent with the equations.
        ``"record"`` (or when the replay fails): the joints from the encoders (rates by
        differences), the modal coordinates from the measured tip fields (each field's value
        on its first mode), zero where nothing measures them. The collocation points lie
        between the nodes, the accelerations by differences of the rates."""
        m, rec, n = self.model, self.rec, self.n
        t = rec.t
        if start == "replay":
            replay = tracking_replay(m, rec)
            if replay is not None:
                Q, Qd = replay
                return self._points(p0_scaled, Q, Qd)
        Q = np.zeros((n, t.size))
        for i, c in enumerate(m.coordinates):
            if c in rec.columns:
                Q[i] = rec.columns[c]
        fields = {f["key"]: f for f in m.tip_fields()}
        outputs = Outputs(m)
        for key, name in outputs.tip_fields.items():
            if name is not None and name in rec.columns and key in fields:
                first = fields[key]["index"][0]
                if not np.any(Q[first]):
                    Q[first] = rec.columns[name]
        for jj, L in m.chain.prismatic:
            if m.coordinates[jj] not in rec.columns:
                Q[jj] = 0.5 * L
        return self._points(p0_scaled, Q, np.gradient(Q, t, axis=1))

    def _points(self, p0_scaled, Q, Qd):
        t = self.rec.t
        Qdd = np.gradient(Qd, t, axis=1)
        Xn = np.vstack([Q, Qd])
        tau_pts = _radau(self.d)[0]
        cols, acc = [], []
        for k in range(self.K):
            for j in range(1, self.d + 1):
                s = tau_pts[j]
                cols.append((1 - s) * Xn[:, k] + s * Xn[:, k + 1])
                acc.append((1 - s) * Qdd[:, k] + s * Qdd[:, k + 1])
        Xc = np.array(cols).T / self.S[:, None]
        A = np.array(acc).T / self.acc_scale[:, None]
        return np.concatenate([p0_scaled, Xn[:, 0] / self.S, Xc.ravel(order="F"),
                               A.ravel(order="F")])

    def reduced_jacobian(self, w_opt, weight):
        """The weighted residuals e and their Jacobian with respect to the free unknowns
        (theta, x0): the node states are eliminated through the linearised constraints,
        dz = -G_dep^-1 G_free dfree."""
        e, Je = self.fun_e(w_opt, weight)
        G = self.fun_g(w_opt)
        e = np.array(e).ravel()
        Je = _sparse(Je)
        G = _sparse(G)
        nfree = self.sizes[0] + self.sizes[1]
        G_free, G_dep = G[:, :nfree], G[:, nfree:]
        lu = splu(G_dep.tocsc())
        dz = -lu.solve(G_free.toarray())
        Jr = Je[:, :nfree].toarray() + Je[:, nfree:] @ dz
        return e, Jr


def tracking_replay(model, rec, frequency_hz=3.0):
    """The model replaying a record: driven by the recorded inputs (held between samples)
    plus a PD on the joints towards the encoders (their rates by differences), critically
    damped at ``frequency_hz`` on the joints' own inertia, which keeps an arm without
    feedback from drifting while leaving the motion the inputs give. It starts in static
    equilibrium under gravity at the first encoder values.

    Parameters
    ----------
    model : flexarm.Model
    rec : Record
    frequency_hz : float

    Returns
    -------
    (ndarray, ndarray) or None
        q and qd at the record's samples, (nq, N) each; None when the record does not measure
        every joint or the replay fails.
    """
    from ..simulation.simulate import simulate

    nj = model.ntau
    if any(c not in rec.columns for c in model.joint_names):
        return None
    t = rec.t - rec.t[0]
    enc = np.vstack([rec.columns[c] for c in model.joint_names])
    enc_rate = np.gradient(enc, t, axis=1)
    q0 = np.zeros(model.nq)
    q0[:nj] = enc[:, 0]
    try:
        q0 = model.static_equilibrium(model.check_q(q0))
        Mjj = np.diag(model.mass_matrix(q0))[:nj]
    except Exception:  # a start outside the stroke: no replay
        return None
    w = 2 * math.pi * frequency_hz
    kp, kd = Mjj * w**2, 2 * Mjj * w
    tau = rec.tau.T

    def law(tt, q, qd):
        k = min(max(int(np.searchsorted(t, tt, side="right")) - 1, 0), t.size - 1)
        return (tau[:, k] + kp * (enc[:, k] - q[:nj]) + kd * (enc_rate[:, k] - qd[:nj]))

    dt = float(np.min(np.diff(t)))
    res = simulate(model, q0, float(t[-1]), dt, controller=law)
    if res.status != "ok" or res.t.size < 2:
        return None
    Q = np.vstack([np.interp(t, res.t, res.q[:, i]) for i in range(model.nq)])
    Qd = np.vstack([np.interp(t, res.t, res.qd[:, i]) for i in range(model.nq)])
    return Q, Qd


_POINTS = weakref.WeakKeyDictionary()  # Equations -> {(index, compiled): functions}


def _point_functions(eq, index, compiled):
    """The implicit residual ``(z, tau, p) -> r`` at one point, z = (q, qd, qdd), and its
    Jacobian with respect to z and the parameters ``index`` (dense, n x (3n + len(index))),
    kept per model structure: a second identification of the same parameters builds nothing.
    Compiled when asked (the points are the fit's cost; cached on disk by content, so a
    structure compiles once): at -O0 at once, the plain flags' build (whose register
    allocation on a dense Jacobian's straight-line code takes far longer) left to a
    background builder for the next runs, the same values to the bit. The compiled
    residual's own derivatives are differences: the fit is given the Jacobian, and only
    CasADi's multipliers at the end would ask for them."""
    cache = _POINTS.setdefault(eq, {})
    key = (index, bool(compiled))
    if key not in cache:
        sq, sqd, sqdd, stau, sp_ = (eq.symbols[k] for k in ("q", "qd", "qdd", "tau", "p"))
        r_expr = eq.parametric["implicit"](sq, sqd, sqdd, stau, sp_)
        zsym = ca.vertcat(sq, sqd, sqdd)
        psel = ca.vertcat(*[sp_[i] for i in index])
        jac = ca.densify(ca.horzcat(ca.jacobian(r_expr, zsym), ca.jacobian(r_expr, psel)))
        point = ca.Function("point", [zsym, stau, sp_], [r_expr])
        point_jac = ca.Function("point_jac", [zsym, stau, sp_], [jac], {"cse": True})
        if compiled:
            with ThreadPoolExecutor(max_workers=2) as pool:
                point, point_jac = pool.map(
                    lambda f: compile_function(f, options={"enable_fd": True}, quick=True),
                    (point, point_jac))
        cache[key] = (point, point_jac)
    return cache[key]


def _name_of(outputs, sensors, label):
    for name in sensors:
        if label in outputs.labels([name]):
            return name
    return label


def _sparse(M):
    """A CasADi matrix as a SciPy CSC matrix (the same compressed-column layout)."""
    M = ca.DM(M)
    sps = M.sparsity()
    return sp.csc_matrix((np.array(M.nonzeros()), np.array(sps.row()), np.array(sps.colind())),
                         shape=M.shape)


def _radau(d):
    """Radau IIA points (0 first), the collocation matrix C (derivative of the Lagrange
    basis at the points), the continuity vector D and the quadrature weights B."""
    pts = np.append(0.0, ca.collocation_points(d, "radau"))
    C, D, B = ca.collocation_coeff(pts[1:])
    C = np.vstack([np.array(C)])  # (d+1) x d in CasADi's convention
    C = np.hstack([np.zeros((d + 1, 1)), C])  # column j (1..d): point j
    return pts, C, np.array(D).ravel(), np.array(B).ravel()


def _linearise(prob, w, weight, free):
    """The condensed Gauss-Newton model at ``w``: the constraints fix the other unknowns
    given the free ones ``free`` to first order (dz = a + B dfree), so the residuals are
    r0 + Jr dfree with r0 = e + J_dep a (the gaps closed along the linearisation) and
    Jr = J_free + J_dep B: the sensitivities of a single-shooting fit, from one sparse
    factorisation."""
    g, G = prob.jac_g(w, weight)
    e, Je = prob.fun_e(w, weight)
    g = np.array(g).ravel()
    e = np.array(e).ravel()
    G = _sparse(G)
    Je = _sparse(Je).tocsc()
    dep = np.setdiff1d(np.arange(w.size), free)
    lu = splu(G[:, dep].tocsc())
    sol = -lu.solve(np.column_stack([g, G[:, free].toarray()]))
    a, B = sol[:, 0], sol[:, 1:]
    JD = Je[:, dep]
    r0 = e + JD @ a
    Jr = Je[:, free].toarray() + JD @ B
    return {"e": e, "g": g, "r0": r0, "Jr": Jr, "a": a, "B": B, "dep": dep, "lu": lu,
            "merit": float(r0 @ r0)}


def _gauss_newton(prob, w, weight, lo, hi, free, max_iter, tol, log=None):
    """Levenberg-Marquardt on the condensed (lifted) Gauss-Newton model of the multiple-
    shooting least squares (Bock's method: the nodes move with the linearised constraints,
    so the gaps close while the free unknowns take damped steps). The damping is
    Marquardt's (scaled by the diagonal of Jr^T Jr: invariant to the units of the unknowns),
    adapted from the ratio of the actual to the predicted decrease of |r0|^2 (Nielsen's
    rule). ``lo``, ``hi``: bounds of the first len(lo) free unknowns (the scaled
    parameters). Returns (w, iterations, converged, message)."""
    lin = _linearise(prob, w, weight, free)
    lam, nu = 1e-3, 2.0
    npar = len(lo)
    for it in range(1, max_iter + 1):
        Jr, r0 = lin["Jr"], lin["r0"]
        A = Jr.T @ Jr
        grad = Jr.T @ r0
        diag = np.maximum(np.diag(A), 1e-12 * max(np.max(np.diag(A)), 1e-300))
        while True:
            try:
                dF = -np.linalg.solve(A + lam * np.diag(diag), grad)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x = w[free[:npar]]
            dF[:npar] = np.clip(x + dF[:npar], lo, hi) - x
            pred = lin["merit"] - float(np.sum((r0 + Jr @ dF) ** 2))
            trial = w.copy()
            trial[free] += dF
            trial[lin["dep"]] += lin["a"] + lin["B"] @ dF
            try:
                new = _linearise(prob, trial, weight, free)
                merit = new["merit"] if np.isfinite(new["merit"]) else math.inf
            except RuntimeError:  # the step left the model's domain
                merit = math.inf
            rho = (lin["merit"] - merit) / pred if pred > 0 and np.isfinite(merit) else -1.0
            if log is not None:
                log(f"  LM {it}: {lin['merit']:.8g} -> {merit:.8g}, rho {rho:.3g}, "
                    f"lambda {lam:.2g}, gaps {np.max(np.abs(lin['g'])):.2g}, "
                    f"theta {trial[free[:npar]]}")
            if rho > 1e-4:
                break
            lam *= nu
            nu *= 2
            if lam > 1e10:
                return w, it, False, "no step lowers the residuals"
        # converged when the step moves no parameter by more than ``tol`` of its standard
        # error ((Jr^T Jr)^-1: the residuals are weighted by the inverse noise levels):
        # further steps cannot change the estimates in any way the data tell
        cov = np.linalg.pinv(A, rcond=1e-15, hermitian=True)[:npar, :npar]
        std = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
        small = bool(np.all(np.abs(dF[:npar]) <= tol * std))
        w, lin = trial, new
        lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
        nu = 2.0
        if small:
            return w, it, True, "converged"
    return w, max_iter, False, f"not converged in {max_iter} iterations"


def _rms(prob, w):
    Y, _ = prob.fun_y(w)
    res = (np.array(Y) - prob.Ymeas) * prob.mask
    return np.sqrt((res**2).sum(axis=1) / prob.mask.sum(axis=1))


def _analyse(prob, w, weight, p_scale):
    """(e, cov, std, corr, condition number, index of the least told parameter, degrees of
    freedom, residual variance) at ``w`` (module notes: the reduced Jacobian)."""
    e, Jr = prob.reduced_jacobian(w, weight)
    npar = len(p_scale)
    dof = max(prob.nres - Jr.shape[1], 1)
    s2 = float(e @ e) / dof
    # the conditioning with every column scaled to one (the unknowns are already scaled)
    norms = np.linalg.norm(Jr, axis=0)
    norms[norms == 0] = 1.0
    _, sv, Vt = np.linalg.svd(Jr / norms, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    keep = sv > sv[0] * 1e-14
    Finv = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep]
    cov = (s2 * Finv / np.outer(norms, norms))[:npar, :npar] * np.outer(p_scale, p_scale)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    if not keep.all():  # directions without information: no finite standard error
        lost = np.max(np.abs(Vt[~keep, :npar]), axis=0) > 1e-3
        std = np.where(lost, math.inf, std)
    # the conditioning of what the record tells about the parameters, the start state
    # eliminated: that of their correlation matrix (the inverse of the marginal information,
    # scaled; a start-state component the record does not see, such as a stiff mode's, is
    # no defect of the estimates)
    if not np.all(np.isfinite(std)) or np.any(std == 0):
        cond = math.inf
        weakest = int(np.argmax(np.where(np.isfinite(std), 0.0, 1.0)))
    else:
        ev, evec = np.linalg.eigh(corr)
        cond = float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf
        weakest = int(np.argmax(np.abs(evec[:, -1])))
    return e, cov, std, corr, cond, weakest, dof, s2


# ---------------------------------------------------------------------------- identify
def identify(model, data, estimate, bounds=None, sensors=None, weights=None, hold="zoh",
             degree=3, start="replay", max_iter=40, tol=1e-2, refine=True, verbose=False):
    """Identify model parameters from a measured manoeuvre.

    Parameters
    ----------
    model : flexarm.Model
        The arm; its parameter values are where the fit starts.
    data : str, Path or dict
        The record (:func:`~flexarm.studies.measured.read_record`): ``t``, ``tau_<joint>`` and the measured sensors.
    estimate : list of str
        Parameter keys to estimate, as ``model.parameter_vector`` names them
        (``payload.mass``, ``payload.offset.x``, ``link3.E``, ``joints.damping.0``, ...).
    bounds : dict, optional
        {key: (low, high)}. Masses, inertias, moduli, densities and damping default to
        (0, inf), the others to none.
    sensors : list of str, optional
        The outputs to fit (default every measured one).
    weights : dict, optional
        {sensor label: weight}, the inverse of each column's noise level (same unit as the
        sensor). Default: estimated from the record, then from the residuals of a first fit.
    hold : {"zoh", "linear"}
        The inputs between samples: held (a digital drive) or linear.
    degree : int
        Radau collocation points per sample interval (3: order 5).
    start : {"replay", "record"}
        Where the unknown states start: a replay of the model on the recorded inputs with its
        joints held to the encoders (:func:`~flexarm.studies.identify.tracking_replay`), or the record itself.
    max_iter, tol : int, float
        The iteration limit of each stage, and the convergence test: no parameter moved by
        more than ``tol`` of its standard error.
    refine : bool
        Weigh each stage after the first by the residuals of the one before (without given
        weights).
    verbose : bool
        Print the iterations.

    Returns
    -------
    Identification

    Raises
    ------
    flexarm.IdentificationError
        For bad data, an unknown parameter key, bad bounds or too few samples.
    """
    if start not in ("replay", "record"):
        raise IdentificationError(f"start must be 'replay' or 'record', not {start!r}.")
    if hold not in HOLDS:
        raise IdentificationError(f"hold must be one of {', '.join(HOLDS)}, not {hold!r}.")
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) \
            or not 1 <= degree <= 9:
        raise IdentificationError(f"degree must be a whole number from 1 to 9, got {degree!r}.")
    tic = time.perf_counter()
    rec = read_record(model, data, sensors)
    keys, p0, p_scale, lo, hi = _parameters(model, estimate, bounds)
    outputs = Outputs(model)
    labels = outputs.labels(rec.sensors)
    n_unknown = 2 * model.nq + len(keys)
    n_meas = rec.t.size * len(labels)
    if n_meas <= n_unknown:
        raise IdentificationError(
            f"column 't' has {rec.t.size} rows: {n_meas} measured values are too few for "
            f"{n_unknown} unknowns (the start state's {2 * model.nq} and {len(keys)} "
            "parameters).")
    if weights is not None:
        for lab in weights:
            if lab not in labels:
                raise IdentificationError(f"weights name {lab!r}, which is not a fitted sensor "
                                          f"({', '.join(labels)}).")
        wv = np.array([float(weights.get(lab, 1.0 / _noise_level(rec.columns[lab])))
                       for lab in labels])
        if not np.all(np.isfinite(wv)) or np.any(wv <= 0):
            raise IdentificationError("weights must be positive finite numbers.")
    else:
        wv = np.array([1.0 / _noise_level(rec.columns[lab]) for lab in labels])
    npar = len(keys)
    free = np.arange(npar + 2 * model.nq)
    theta = p0 / p_scale
    iterations, passes, stages = 0, 0, []
    converged, message = True, "not solved: the record cannot tell a parameter at all"
    phases = {"build_s": 0.0, "replay_s": 0.0, "solve_s": 0.0}
    # globalisation: the horizon grows (module notes), each stage starting from the
    # estimates of the one before and a replay of the model that carries them
    for n_s in _horizons(rec.t.size, n_unknown, len(labels)):
        t_b = time.perf_counter()
        sub = _head(rec, n_s)
        current = model.with_overrides(overrides_for(model, dict(zip(keys, theta * p_scale))))
        replay = tracking_replay(current, sub) if start == "replay" else None
        phases["replay_s"] += time.perf_counter() - t_b
        t_b = time.perf_counter()
        if replay is None:
            prob = _Problem(model, sub, keys, p_scale, degree, hold)
            w0 = prob.guess(theta, "record")
        else:
            prob = _Problem(model, sub, keys, p_scale, degree, hold,
                            state_scale=_scales_from(replay[0], replay[1], sub.t))
            w0 = prob._points(theta, *replay)
        phases["build_s"] += time.perf_counter() - t_b
        t_b = time.perf_counter()
        if not stages:
            # a parameter the record cannot tell at all (its column of the reduced Jacobian
            # zero to rounding) would send the solver along a flat valley: not fitted
            cond0 = _analyse(prob, w0, wv, p_scale)[4]
            if cond0 > NO_INFORMATION:
                converged = False
                if n_s < rec.t.size:  # the outputs over the whole record, unfitted
                    prob = _Problem(model, rec, keys, p_scale, degree, hold)
                    w0 = prob.guess(theta, "record")
                break
        w0, it, converged, message = _gauss_newton(
            prob, w0, wv, lo / p_scale, hi / p_scale, free, max_iter, tol,
            log=print if verbose else None)
        phases["solve_s"] += time.perf_counter() - t_b
        iterations += it
        passes += 1
        stages.append({"samples": int(n_s), "iterations": int(it), "message": message})
        theta = w0[:npar]
        if weights is None and refine:  # the next stage weighs by these residuals
            rms = _rms(prob, w0)
            wv = np.where(rms > 0, 1.0 / np.maximum(rms, 1e-300), wv)
    solver_status = message
    st = {"success": converged}
    Y, nodes = prob.fun_y(w0)
    nw = prob.w.shape[0]
    theta = w0[:len(keys)] * p_scale
    e, cov, std, corr, cond, weakest, dof, s2 = _analyse(prob, w0, wv, p_scale)
    npar = len(keys)
    status = "ok"
    if cond > CONDITION_LIMIT:
        status = (f"the information matrix is near-singular (condition number {cond:.2g}): "
                  f"the data cannot tell {keys[weakest]}.")
    elif not st.get("success"):
        status = f"the fit did not converge ({solver_status}): the estimates are not a fit."
    else:
        pairs = [(abs(corr[i, j]), i, j) for i in range(npar) for j in range(i + 1, npar)]
        worst = max(pairs) if pairs else (0.0, 0, 0)
        small = [i for i in range(npar) if std[i] > abs(theta[i])]
        if worst[0] > MAX_CORRELATION:
            _, i, j = worst
            status = (f"{keys[i]} and {keys[j]} are correlated ({corr[i, j]:.4f}): the data "
                      "cannot tell them apart.")
        elif small:
            i = small[0]
            status = (f"the standard error of {keys[i]} ({std[i]:.3g}) exceeds its estimate "
                      f"({theta[i]:.3g}): the data cannot tell it.")
    estimates = {k: float(v) for k, v in zip(keys, theta)}
    fitted_model = model.with_overrides(overrides_for(model, estimates))
    Y = np.array(Y)
    nodes = np.array(nodes)
    fitted = {lab: Y[i] for i, lab in enumerate(labels)}
    residual_rms = {lab: float(np.sqrt(np.sum(((Y[i] - prob.Ymeas[i]) * prob.mask[i]) ** 2)
                                       / prob.mask[i].sum())) for i, lab in enumerate(labels)}
    solve_s = time.perf_counter() - tic
    info = {"method": "multiple shooting, a node at every sample, Radau collocation; "
                      "Levenberg-Marquardt on the condensed Gauss-Newton model; the horizon "
                      "grown in stages",
            "hold": hold, "degree": degree, "passes": passes, "stages": stages,
            "solver_status": solver_status,
            "condition_number": cond, "degrees_of_freedom": dof,
            "residual_variance": s2, "samples": int(rec.t.size),
            "unknowns": int(nw), **phases}
    return Identification(
        estimates=estimates, std={k: float(v) for k, v in zip(keys, std)}, correlation=corr,
        keys=keys, start={k: float(v) for k, v in zip(keys, p0)}, residual_rms=residual_rms,
        status=status, iterations=iterations, solve_s=solve_s, model=fitted_model, t=rec.t,
        measured=dict(rec.columns), fitted=fitted, states=(nodes * 1.0).T, weights=dict(
            zip(labels, wv.tolist())), info=info)


def _scales_from(Q, Qd, t):
    """Scales of the unknowns from a motion (q, qd at the samples): each coordinate's,
    rate's and acceleration's largest magnitude, floored at 1e-3 of the largest of its kind
    so that a coordinate at rest keeps a finite scale."""
    Qdd = np.gradient(Qd, t, axis=1)
    out = []
    for X in (Q, Qd, Qdd):
        m = np.max(np.abs(X), axis=1)
        out.append(np.maximum(m, 1e-3 * max(float(np.max(m)), 1e-12)))
    return tuple(out)


def _horizons(n, n_unknown, n_labels):
    """The samples of the fit's stages: a first horizon of about a fifteenth of the record
    (at least 50 samples, and three times the measured values the unknowns need), then three
    times longer each, the last the whole record once the next would pass its half."""
    first = max(50, n // 15, math.ceil(3 * n_unknown / max(n_labels, 1)))
    out = []
    k = first
    while k < n / 2:
        out.append(int(k) + 1)
        k *= 3
    out.append(n)
    return out


def _head(rec, n):
    """The first n samples of a record."""
    if n >= rec.t.size:
        return rec
    return Record(t=rec.t[:n], tau=rec.tau[:n], columns={k: v[:n] for k, v in rec.columns.items()},
                  sensors=rec.sensors)
