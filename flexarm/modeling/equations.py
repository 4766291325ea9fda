"""The equations of motion of one model structure, and everything derived and compiled from
them (one owner: simulation, linearisation, optimisation and sweeps ask it, never a cache).

Euler-Lagrange equations by CasADi automatic differentiation of the energies of the paper's
eqs. (22)-(26) (no hand-derived dynamics; the paper's assembled eqs. (27)-(31) are not needed):

    M(q) qdd + h(q, qd) + dV/dq = B tau - D qd_joints - beta K_f(q) qd_f

with M = d2T/dqd2, h = (d/dq dT/dqd) qd - dT/dq, the joint viscous damping D, and the
stiffness-proportional structural damping of the modal coordinates, K_f = d2(strain)/dq_f2 at
the current configuration (it depends on the protruding length r). The physical parameters
p stay symbolic: one :class:`Equations` per model structure serves every parameter value.

The exact Jacobian of the ODE xdot = (qd, M^-1 rhs) is

    d(qdd)/dx = -M^-1 d(M qdd - rhs)/dx  at qdd = M^-1 rhs,    d(qdd)/dtau = M^-1 B,

its upper half [0 I]; it is derived from the residual (one derivative less than
differentiating through the solve) and compiled beside the ODE. Every M^-1 is a symbolic
LDL^T solve (M is symmetric positive definite), more accurate than CasADi's expanded solve
on the ill-conditioned M of a stiff arm (joint inertias beside modal masses).

The ODE (``ode``: what CVODES integrates in simulations, sweeps and replays, with its
Newton matrices, and what the multiple-shooting transcription's collocation integrator
steps) solves with M assembled from the velocities' Jacobians instead: T is a sum of
quadratic forms 1/2 f_k^T W_k f_k of velocities linear in qd (material points, section
rotation rates, bodies, drives; ``flexarm.modeling.energies.Energies.kinetic_terms``), so
M = sum A_k^T W_k A_k with A_k = df_k/dqd. It equals the Hessian of T to rounding in about
half its operations. The implicit residual (IDAS and the direct-collocation NLPs), the
linearisations the controllers are designed on (outputs included), ``explicit`` and
``mass_matrix`` keep the Hessian.

The collocation's per-point derivatives (``point_derivatives``: IPOPT's Jacobian and
Hessian of the residual at each point) are differentiated from the virtual power mu' r, one
scalar written with the same kinetic terms: with f_k(q, v) = A_k(q) v,

    mu' M qdd = sum f_k(q, mu)' W_k f_k(q, qdd),
    mu' h = sum D_q[f_k(q, qd)' W_k f_k(q, mu)] qd - D_q[T_k] mu

(directional derivatives, forward sweeps), its common subexpressions eliminated before it is
differentiated. Its Hessian is that of mu' (M qdd - rhs), and the gradient in mu, r, gives
the Jacobian, both to rounding in about half the operations: half the VM time of a first
optimisation, and half the compiler's.

The compiled ODE is composed of pieces rather than compiled as one expression: the kinetic
terms in contiguous groups of at most about :data:`PIECE_LIMIT` instructions, each giving
its share of M and of h (differentiated from the group's own T), then the applied forces
and one LDL^T solve; its stiff Newton matrix likewise (the groups' M, one LDL^T
factorisation, the forces' rates and their solves in column blocks). gcc compiles each
piece as its own C function, and its time grows steeply with one function's size (its
register allocator on one basic block), so pieces compile much faster than one expression,
and at ``-O3 -march=native`` (:data:`flexarm.runtime.codegen.FAST_LIMIT` applies to the
largest piece). The forces and the solve are one piece each, and the solve grows as n^3:
for arms of many tens of coordinates it exceeds FAST_LIMIT and the whole library compiles
with the plain flags (:data:`flexarm.runtime.codegen.FLAGS`, ``-Og``), as does an ODE with
its exact Jacobian. Without a compiler the ODE is the one SX Function (faster on CasADi's
VM). The compiled ODE equals ``parametric["ode"]`` to rounding.

The integrators' Newton matrix need not be that derivative: its stiff part, with the
mass matrix, the stiffness dV/dq and the rates of the applied forces (joint and structural
damping, inputs) exact and the velocity terms left out, costs an order of magnitude less
than the exact one, and the modes that make the problem stiff are in it.
"""

from collections import OrderedDict

import casadi as ca

from ..runtime.codegen import compile_function, compiler
from .energies import build_energies

__all__ = ["Equations", "JACOBIANS", "PIECE_LIMIT", "SHARED_STRUCTURES", "equations_for"]

JACOBIANS = ("exact", "differences", "stiff")
#: the most instructions (CasADi's VM) of one kinetic piece of the compiled ODE (module notes)
PIECE_LIMIT = 15_000


def _groups(sizes, limit):
    """Contiguous (start, end) ranges of ``sizes`` summing to at most ``limit`` each (an
    item larger than ``limit`` alone)."""
    ranges, start, total = [], 0, 0
    for k, size in enumerate(sizes):
        if k > start and total + size > limit:
            ranges.append((start, k))
            start, total = k, 0
        total += size
    return ranges + [(start, len(sizes))] if sizes else ranges


def _packed(M):
    """The lower triangle of a symmetric SX matrix, column by column."""
    n = M.shape[0]
    return ca.vertcat(*[M[i, j] for j in range(n) for i in range(j, n)])


def _unpacked(v, n):
    """The symmetric n x n SX matrix of a packed lower triangle ``v``."""
    M = ca.SX(n, n)
    k = 0
    for j in range(n):
        for i in range(j, n):
            M[i, j] = v[k]
            M[j, i] = v[k]
            k += 1
    return M


def _ldl(M):
    """The LDL^T factors of a symmetric positive definite SX matrix, packed as its lower
    triangle column by column (d on the diagonal, L below it)."""
    n = M.shape[0]
    zero = ca.SX(0)
    L, d = {}, [None] * n
    for j in range(n):
        d[j] = M[j, j] - sum((L[j, k] ** 2 * d[k] for k in range(j)), zero)
        for i in range(j + 1, n):
            L[i, j] = (M[i, j] - sum((L[i, k] * L[j, k] * d[k] for k in range(j)), zero)) / d[j]
    return ca.vertcat(*[d[j] if i == j else L[i, j] for j in range(n) for i in range(j, n)])


def _ldl_solve(factors, B):
    """M^-1 B from the packed LDL^T factors of M (:func:`_ldl`)."""
    n = B.shape[0]
    zero = ca.SX(0)
    F = _unpacked(factors, n)
    columns = []
    for c in range(B.shape[1]):
        y = [None] * n
        for i in range(n):
            y[i] = B[i, c] - sum((F[i, k] * y[k] for k in range(i)), zero)
        x = [None] * n
        for i in reversed(range(n)):
            x[i] = y[i] / F[i, i] - sum((F[k, i] * x[k] for k in range(i + 1, n)), zero)
        columns.append(ca.vertcat(*x))
    return ca.horzcat(*columns) if columns else ca.SX(n, 0)


def _spd_solve(M, B):
    """M^-1 B for a symmetric positive definite SX matrix M by a symbolic LDL^T
    factorisation, which needs no pivoting on such a matrix and so keeps the accuracy of a
    numerical Cholesky solve (CasADi's expanded ``solve`` loses about three more digits on
    the ill-conditioned mass matrices here, cond(M) ~ 1e7), in a third of its operations."""
    return _ldl_solve(_ldl(M), B)


#: The ODE's inputs (x, tau, p) its compiled Jacobian companion differentiates.
_ODE_DIFF_IN = [True, True, False]


def _external_options(diff_in, jacobian):
    """The options of a compiled product's external: its Jacobian by forward differences, or
    from the companion compiled beside it for the inputs ``diff_in``."""
    return ({"enable_fd": True, "fd_method": "forward"} if jacobian == "differences"
            else {"is_diff_in": diff_in})


def _check_jacobian(jacobian):
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {', '.join(JACOBIANS)}, not {jacobian!r}.")


#: How many model structures' :class:`Equations` a process keeps for :func:`equations_for`
#: (the least recently asked is dropped first).
SHARED_STRUCTURES = 16

_shared = OrderedDict()  # structure key -> Equations, the most recently asked last


def equations_for(chain):
    """The :class:`Equations` of ``chain``'s structure, derived once per process.

    Two chains of the same :meth:`~flexarm.modeling.chain.Chain.structure_key` (the model
    file with its parameter values blanked) have the same equations up to the values of p,
    which stay symbolic; so every model loaded from the same file, whatever its masses,
    moduli or payload, shares one derivation and everything compiled from it. A pure cache:
    what it returns is what ``Equations(chain)`` would derive.

    Parameters
    ----------
    chain : flexarm.modeling.chain.Chain

    Returns
    -------
    Equations
    """
    key = chain.structure_key()
    if key in _shared:
        _shared.move_to_end(key)
        return _shared[key]
    derived = _shared[key] = Equations(chain)
    while len(_shared) > SHARED_STRUCTURES:
        _shared.popitem(last=False)
    return derived


class Equations:
    """The equations of motion of a chain with its physical parameters p symbolic.

    Parameters
    ----------
    chain : flexarm.modeling.chain.Chain

    Attributes
    ----------
    name : str
        The chain's name (it names the compiled libraries).
    nq, ntau : int
        Numbers of generalised coordinates and of joint inputs.
    flexible_index : list of int
        Indices of the modal coordinates in q.
    parameter_names : list of str
        Names of the entries of p, in order.
    parametric : dict of casadi.Function
        SX Functions with p as the last input: ``mass_matrix`` (q, p), ``bias``
        (q, qd, tau, p), ``explicit`` (q, qd, tau, p), ``ode`` (x, tau, p), ``implicit``
        (q, qd, qdd, tau, p), ``energy`` (q, qd, p), ``stiffness`` (q, p),
        ``potential_gradient`` (q, p).
    specs : dict
        For each name of ``parametric``: (inputs, outputs, input names, output names) without p.
    symbols : dict
        The SX symbols (q, qd, qdd, tau, p) and expressions (T, V, M the Hessian of T,
        rhs, qdd_expr = M^-1 rhs, and M_ode, qdd_ode: the assembled mass matrix and the
        accelerations of ``parametric["ode"]``, equal to M and qdd_expr to rounding; the
        compiled ODE is composed of pieces equal to them to rounding).

    Notes
    -----
    Compiled Functions take p as data: their derivatives with respect to p are declared
    zero (``is_diff_in``); differentiate the ``compiled=False`` Functions for parameter
    sensitivities.
    """

    def __init__(self, chain):
        nq, nj = chain.nq, chain.njoints
        q = ca.SX.sym("q", nq)
        qd = ca.SX.sym("qd", nq)
        qdd = ca.SX.sym("qdd", nq)
        tau = ca.SX.sym("tau", nj)
        p = chain.params.vector
        en = build_energies(chain, q, qd)
        T, V = en.kinetic, en.potential
        dT_dqd = ca.gradient(T, qd)
        M = ca.jacobian(dT_dqd, qd)
        M = 0.5 * (M + M.T)
        h = ca.jtimes(dT_dqd, q, qd) - ca.gradient(T, q)
        dV = ca.gradient(V, q)
        Q = ca.SX.zeros(nq)
        for j, joint in enumerate(chain.joints):
            Q[j] = tau[j] - joint.damping * qd[j]
        fi = en.flexible_index
        if fi:
            qf = ca.vertcat(*[q[i] for i in fi])
            Kf = ca.hessian(en.strain, qf)[0]
            beta = ca.vertcat(*en.damping_ratio)
            qdf = ca.vertcat(*[qd[i] for i in fi])
            damp = -(beta * (Kf @ qdf))
            for k, i in enumerate(fi):
                Q[i] = Q[i] + damp[k]
        rhs = Q - h - dV
        acc = _spd_solve(M, rhs)
        # the ODE (the integrators' hot loop) solves with M assembled as sum A^T W A
        # (module notes): the Hessian of T to rounding, in half its operations
        shares = []  # each kinetic term's share A^T W A (the compiled ODE's pieces sum them)
        for f, W in en.kinetic_terms:
            A = ca.jacobian(f, qd)
            shares.append(A.T @ W @ A)
        M_ode = sum(shares, ca.SX.zeros(nq, nq))
        M_ode = 0.5 * (M_ode + M_ode.T)
        acc_ode = _spd_solve(M_ode, rhs)
        x = ca.vertcat(q, qd)
        self.specs = {
            "mass_matrix": ([q], [M], ["q"], ["M"]),
            "bias": ([q, qd, tau], [rhs], ["q", "qd", "tau"], ["rhs"]),
            "explicit": ([q, qd, tau], [acc], ["q", "qd", "tau"], ["qdd"]),
            "ode": ([x, tau], [ca.vertcat(qd, acc_ode)], ["x", "tau"], ["xdot"]),
            "implicit": ([q, qd, qdd, tau], [M @ qdd - rhs], ["q", "qd", "qdd", "tau"],
                         ["residual"]),
            "energy": ([q, qd], [T, V, en.strain, en.potential - en.strain], ["q", "qd"],
                       ["T", "V", "strain", "gravity"]),
            "stiffness": ([q], [ca.hessian(V, q)[0]], ["q"], ["K"]),
            "potential_gradient": ([q], [dV], ["q"], ["dV"]),
        }
        self.parametric = {
            key: ca.Function(key, ins + [p], outs, names_in + ["p"], names_out)
            for key, (ins, outs, names_in, names_out) in self.specs.items()}
        self.symbols = dict(q=q, qd=qd, tau=tau, qdd=qdd, p=p, T=T, V=V, M=M, M_ode=M_ode,
                            rhs=rhs, qdd_expr=acc, qdd_ode=acc_ode)
        self.name = chain.name
        self.nq, self.ntau = nq, nj
        self.flexible_index = list(fi)
        self.parameter_names = list(chain.params.names)
        self._forces = (Q, dV)  # the applied forces and the potential's gradient
        # (f, W, A^T W A) of each kinetic term
        self._kinetic_terms = [(f, W, M) for (f, W), M in zip(en.kinetic_terms, shares)]
        self._products = {}
        self._stats = {}

    # ------------------------------------------------------------------ helpers
    def _memo(self, key, build):
        if key not in self._products:
            self._products[key] = build()
        return self._products[key]

    def _compile(self, kind, fun, companions, diff_in, jacobian, background=False):
        """``fun`` compiled with ``companions`` (or with forward differences), loaded once
        (``background``: see :func:`flexarm.runtime.codegen.compile_function`)."""
        stats = {}
        options = _external_options(diff_in, jacobian)
        # the ODE is the integrators' hot loop: -O3 with FMA when its pieces are small
        # (codegen.FAST_FLAGS); the implicit residual also serves the NLPs, whose IPOPT
        # outcomes move with rounding, so it keeps the plain flags (the VM's values)
        out = compile_function(fun, companions, options, stats, fast=kind == "ode",
                               background=background)
        stats["jacobian"] = jacobian if stats.get("compiled") else "exact"
        self._stats[(kind, jacobian)] = stats
        return out

    def _state_jacobian(self):
        """SX (A, B) = d(xdot)/dx, d(xdot)/dtau of the ODE, from the residual (module notes)."""
        s = self.symbols
        q, qd, qdd, tau, M, rhs = s["q"], s["qd"], s["qdd"], s["tau"], s["M_ode"], s["rhs"]
        n, nj = self.nq, self.ntau
        acc = s["qdd_ode"]
        x = ca.vertcat(q, qd)
        drx = ca.substitute(ca.jacobian(M @ qdd - rhs, x), qdd, acc)
        A = ca.vertcat(ca.horzcat(ca.SX(n, n), ca.SX.eye(n)), -_spd_solve(M, drx))
        B = ca.vertcat(ca.SX(n, nj), _spd_solve(M, ca.jacobian(rhs, tau)))
        return A, B

    # ------------------------------------------------------------------ products
    def ode(self, compiled=True, jacobian="differences"):
        """The ODE ``(x, tau, p) -> xdot``, x = [q; qd].

        Parameters
        ----------
        compiled : bool
            Compile to C once per model structure (cached on disk; the VM without a
            compiler). False: the SX Function (exact AD, no compilation).
        jacobian : {"exact", "differences", "stiff"}
            How the compiled Function's Jacobian (the integrators' Newton matrix) is
            computed: the exact Jacobian compiled into the same library, forward
            differences of the compiled code (the SUNDIALS default), or the stiff part of
            the Jacobian (M, dV/dq and the forces' rates exact, the velocity terms h and
            dM/dq qdd left out: a Newton matrix, not a derivative; do not differentiate a
            ``"stiff"`` Function for anything else).

        Returns
        -------
        casadi.Function
        """
        _check_jacobian(jacobian)
        if not compiled:
            return self.parametric["ode"]
        return self._memo(("ode", jacobian), lambda: self._compiled_ode(jacobian))

    def _ode_pieces(self):
        """The SX Functions the compiled ODE is composed of (module notes): over contiguous
        groups of the kinetic terms, ``(q, qd, p) -> (M_k packed, h_k)``; the applied forces
        ``(q, qd, tau, p) -> Q - dV/dq``; and the LDL^T solve ``(M packed, r) -> M^-1 r``.
        A group's size is estimated from its terms' own sizes, which count the motion they
        share once each, so groups come out at about half of PIECE_LIMIT."""
        s = self.symbols
        q, qd, tau, p = s["q"], s["qd"], s["tau"], s["p"]
        n = self.nq
        args = [q, qd, p]

        def bias(T):  # h = (d/dq dT/dqd) qd - dT/dq
            return ca.jtimes(ca.gradient(T, qd), q, qd) - ca.gradient(T, q)

        masses, energies, sizes = [], [], []  # each kinetic term's M_k (packed) and T_k
        for f, W, share in self._kinetic_terms:
            masses.append(_packed(share))
            energies.append(0.5 * ca.dot(f, W @ f))
            sizes.append(ca.Function("share", args, [masses[-1], bias(energies[-1])])
                         .n_instructions())
        pieces = []
        for k, (a, b) in enumerate(_groups(sizes, PIECE_LIMIT)):
            # h of the group's T (one reverse sweep through the motion its terms share)
            M = sum(masses[a:b], ca.SX(0))
            pieces.append(ca.Function(f"kinetic_{k}", args, [M, bias(sum(energies[a:b]))],
                                      {"cse": True}))
        Q, dV = self._forces
        forces = ca.Function("forces", [q, qd, tau, p], [Q - dV], {"cse": True})
        packed = ca.SX.sym("M", n * (n + 1) // 2)
        r = ca.SX.sym("r", n)
        solve = ca.Function("solve", [packed, r], [_spd_solve(_unpacked(packed, n), r)],
                            {"cse": True})
        return pieces, forces, solve

    def _mx_symbols(self):
        """MX symbols (x, tau, p) of a composed Function, and q, qd."""
        n = self.nq
        x = ca.MX.sym("x", 2 * n)
        return (x, ca.MX.sym("tau", self.ntau), ca.MX.sym("p", self.symbols["p"].shape[0]),
                x[:n], x[n:])

    def _stiff_companion(self, name, pieces):
        """The stiff part of the ODE's Jacobian, composed of its pieces: the mass matrix, the
        stiffness dV/dq and the applied forces' rates (damping, inputs) exact, the velocity
        terms h(q, qd) and dM/dq left out. A Newton matrix for the integrators, not a
        derivative."""
        s = self.symbols
        n, nj = self.nq, self.ntau
        Q, dV = self._forces
        # M^-1 [d(dV - Q)/dq, -dQ/dqd, -dQ/dtau]: one factorisation for every column
        R = ca.horzcat(ca.jacobian(dV - Q, s["q"]), -ca.jacobian(Q, s["qd"]),
                       -ca.jacobian(Q, s["tau"]))
        packed_sym = ca.SX.sym("M", n * (n + 1) // 2)
        factor = ca.Function("ldl", [packed_sym], [_ldl(_unpacked(packed_sym, n))], {"cse": True})
        # the kinetic pieces' h goes unused: pieces giving M alone were slower on arms of
        # many modes (scripts/bench.py's Newton-matrix rows)
        x, tau, p, q, qd = self._mx_symbols()
        factors = factor(sum((piece(q, qd, p)[0] for piece in pieces), 0))
        # the columns in blocks of about PIECE_LIMIT instructions, for their rates and for
        # their solves (about 2 n^2 each)
        args = [s["q"], s["qd"], s["tau"], s["p"]]
        sizes = [ca.Function("rate", args, [R[:, c]]).n_instructions() + 2 * n * n
                 for c in range(R.shape[1])]
        blocks = []
        for a, b in _groups(sizes, PIECE_LIMIT):
            rates = ca.Function(f"stiff_rates_{a}", args, [R[:, a:b]], {"cse": True})
            R_sym = ca.SX.sym("R", R[:, a:b].sparsity())
            solve = ca.Function(f"stiff_solve_{a}", [packed_sym, R_sym],
                                [_ldl_solve(packed_sym, R_sym)], {"cse": True})
            blocks.append(solve(factors, rates(q, qd, tau, p)))
        Y = ca.horzcat(*blocks)
        A = ca.vertcat(ca.horzcat(ca.MX(n, n), ca.MX.eye(n)), -Y[:, :2 * n])
        B = ca.vertcat(ca.MX(n, nj), -Y[:, 2 * n:])
        return ca.Function(f"jac_{name}", [x, tau, p, ca.MX.sym("out_xdot", 2 * n)],
                           [A, B, ca.MX(2 * n, p.shape[0])], ["x", "tau", "p", "out_xdot"],
                           ["jac_xdot_x", "jac_xdot_tau", "jac_xdot_p"])

    def build_ahead(self, jacobian="differences"):
        """Start compiling the ODE (with ``jacobian``, as :meth:`ode`) and the energies
        (:meth:`energy`) in a background process when they are not cached, and return at
        once: a simulation later in this run (an optimisation's replay) then loads them
        instead of waiting for the compiler (:meth:`ode` waits for a build in flight).
        Nothing happens without a compiler.

        Parameters
        ----------
        jacobian : {"exact", "differences", "stiff"}
            The Jacobian the later simulation asks for.
        """
        _check_jacobian(jacobian)
        if compiler() is None:
            return
        if ("ode", jacobian) not in self._products:
            fun, companions = self._ode_function(jacobian)
            compile_function(fun, companions, _external_options(_ODE_DIFF_IN, jacobian),
                             fast=True, ahead=True)
        if ("energy", True) not in self._products:
            compile_function(self.parametric["energy"], ahead=True)

    def _compiled_ode(self, jacobian):
        if compiler() is None:  # on CasADi's VM one SX Function is faster than the pieces
            return self._compile("ode", self.parametric["ode"], (), _ODE_DIFF_IN, jacobian)
        fun, companions = self._ode_function(jacobian)
        return self._compile("ode", fun, companions, _ODE_DIFF_IN, jacobian)

    def _ode_function(self, jacobian):
        """The compiled ODE's composed Function and its Jacobian companions."""
        # composed of pieces (module notes): gcc's time grows steeply with one C function's
        # size, not with their number
        pieces, forces, solve = self._memo(("ode_pieces",), self._ode_pieces)
        name = f"{self.name}_ode"
        x, tau, p, q, qd = self._mx_symbols()
        packed, h = 0, 0
        for piece in pieces:
            m_k, h_k = piece(q, qd, p)
            packed, h = packed + m_k, h + h_k
        xdot = ca.vertcat(qd, solve(packed, forces(q, qd, tau, p) - h))
        fun = ca.Function(name, [x, tau, p], [xdot], ["x", "tau", "p"], ["xdot"])
        companions = ()
        if jacobian == "stiff":
            companions = (self._stiff_companion(name, pieces),)
        elif jacobian == "exact":
            s, n2 = self.symbols, 2 * self.nq
            A, B = self._state_jacobian()  # one SX Function: its AD shares the sweeps
            jac = ca.Function(f"jac_{name}", [ca.vertcat(s["q"], s["qd"]), s["tau"], s["p"],
                                              ca.SX.sym("out_xdot", n2)],
                              [A, B, ca.SX(n2, s["p"].shape[0])],
                              ["x", "tau", "p", "out_xdot"],
                              ["jac_xdot_x", "jac_xdot_tau", "jac_xdot_p"], {"cse": True})
            companions = (jac,)
        return fun, companions

    def implicit(self, compiled=True, jacobian="differences", background=False):
        """The implicit residual ``(q, qd, qdd, tau, p) -> M(q) qdd - rhs(q, qd, tau)``.

        Parameters
        ----------
        compiled : bool
            As for :meth:`ode`.
        jacobian : {"exact", "differences", "stiff"}
            The compiled Function's Jacobian: exact (compiled beside it), forward
            differences, or the stiff part (a Newton matrix only), as for :meth:`ode`.
        background : bool
            With ``jacobian="differences"``: when not cached, compiled in the background and
            on CasADi's VM meanwhile (the same values to the bit:
            :func:`flexarm.runtime.codegen.compile_function`), for callers that need its
            values, not its speed, from the start (the NLPs given the per-point derivatives).

        Returns
        -------
        casadi.Function
        """
        _check_jacobian(jacobian)
        if not compiled:
            return self.parametric["implicit"]
        if background and jacobian == "differences":
            return self._memo(("implicit", "background"),
                              lambda: self._compiled_implicit(jacobian, True))
        return self._memo(("implicit", jacobian), lambda: self._compiled_implicit(jacobian))

    def _compiled_implicit(self, jacobian, background=False):
        s = self.symbols
        args = [s["q"], s["qd"], s["qdd"], s["tau"], s["p"]]
        names = ["q", "qd", "qdd", "tau", "p"]
        r = s["M"] @ s["qdd"] - s["rhs"]
        name = f"{self.name}_implicit"
        fun = ca.Function(name, args, [r], names, ["residual"], {"cse": True})
        companions = ()
        if jacobian in ("exact", "stiff"):
            nominal = ca.SX.sym("out_residual", self.nq)
            if jacobian == "exact":  # from the virtual power, as the point derivatives
                r_power = self._power_residual()[2]
                blocks = [ca.jacobian(r_power, a) for a in args[:4]]
            else:  # the stiff part (see _stiff_companion): M, dV/dq and the forces' rates
                Q, dV = self._forces
                blocks = [ca.jacobian(dV - Q, s["q"]), -ca.jacobian(Q, s["qd"]), s["M"],
                          -ca.jacobian(Q, s["tau"])]
            blocks.append(ca.SX(self.nq, s["p"].shape[0]))
            jac = ca.Function(f"jac_{name}", args + [nominal], blocks, names + ["out_residual"],
                              [f"jac_residual_{k}" for k in names], {"cse": True})
            companions = (jac,)
        return self._compile("implicit", fun, companions, [True] * 4 + [False], jacobian,
                             background)

    def jacobian(self, compiled=True):
        """The exact Jacobian of the ODE, ``(x, tau, p) -> (A, B)`` with A = d(xdot)/dx
        (upper half [0 I]) and B = d(xdot)/dtau.

        Parameters
        ----------
        compiled : bool
            The compiled library's Jacobian (the one the integrators use), or an SX Function
            of the same expressions.

        Returns
        -------
        casadi.Function
        """
        if not compiled:
            return self._memo(("jacobian", False), self._symbolic_jacobian)
        return self._memo(("jacobian", True), self._compiled_jacobian)

    def _symbolic_jacobian(self):
        s = self.symbols
        A, B = self._state_jacobian()
        return ca.Function(f"{self.name}_ode_jacobian", [ca.vertcat(s["q"], s["qd"]),
                           s["tau"], s["p"]], [A, B], ["x", "tau", "p"], ["A", "B"],
                           {"cse": True})

    def _compiled_jacobian(self):
        ode = self.ode(compiled=True, jacobian="exact")
        n2, nj, n_p = 2 * self.nq, self.ntau, len(self.parameter_names)
        x, tau, p = ca.MX.sym("x", n2), ca.MX.sym("tau", nj), ca.MX.sym("p", n_p)
        if not self.compile_stats("ode", "exact").get("compiled"):
            return self._symbolic_jacobian()
        blocks = ode.jacobian()(x, tau, p, ca.DM.zeros(n2))
        return ca.Function(f"{self.name}_ode_jacobian", [x, tau, p], list(blocks[:2]),
                           ["x", "tau", "p"], ["A", "B"])

    def energy(self, compiled=True):
        """The energies ``(q, qd, p) -> (T, V, strain, gravity)`` (every recorded sample of a
        simulation evaluates them).

        Parameters
        ----------
        compiled : bool
            Compiled to C once per model structure (cached on disk; the VM without a
            compiler), or the SX Function.

        Returns
        -------
        casadi.Function
        """
        if not compiled:
            return self.parametric["energy"]
        return self._memo(("energy", True), lambda: compile_function(self.parametric["energy"]))

    def compile_stats(self, kind="ode", jacobian="differences"):
        """The compilation of a compiled product (``kind`` "ode" or "implicit"): a dict with
        ``compile_s``, ``cached``, ``compiled``, ``library``, ``flags`` and ``jacobian``
        (empty before it was built)."""
        return dict(self._stats.get((kind, jacobian), {}))

    def rigid_submodel(self):
        """The rigid sub-model (modal coordinates, rates and accelerations held at zero):
        ``(x_j, tau, p) -> (xdot_j, A, B)`` of M_jj(q_j, 0) qdd_j = rhs_j(q_j, 0, 0, tau), the
        joint rows (the paper's design model).

        Returns
        -------
        casadi.Function
            Outputs ``xdot``, ``A`` = d(xdot)/dx and ``B`` = d(xdot)/dtau.
        """
        return self._memo(("reduced", True), lambda: self._reduced(True))

    def flexible_linearization(self):
        """``(x, tau, p) -> (xdot, A, B)`` of the full model (SX, exact AD).

        Returns
        -------
        casadi.Function
        """
        return self._memo(("reduced", False), lambda: self._reduced(False))

    def _reduced(self, rigid):
        s = self.symbols
        q, qd, tau, p = s["q"], s["qd"], s["tau"], s["p"]
        M, rhs = s["M"], s["rhs"]
        if rigid:
            nj, fi = self.ntau, self.flexible_index
            zeros = ca.DM.zeros(2 * len(fi))
            modal = ca.vertcat(*[q[i] for i in fi], *[qd[i] for i in fi])
            M = ca.substitute(M[:nj, :nj], modal, zeros)
            rhs = ca.substitute(rhs[:nj], modal, zeros)
            x = ca.vertcat(q[:nj], qd[:nj])
            xdot = ca.vertcat(qd[:nj], _spd_solve(M, rhs))
        else:
            x = ca.vertcat(q, qd)
            xdot = ca.vertcat(qd, _spd_solve(M, rhs))
        return ca.Function("rigid_ode" if rigid else "flexible_ode", [x, tau, p],
                           [xdot, ca.jacobian(xdot, x), ca.jacobian(xdot, tau)],
                           ["x", "tau", "p"], ["xdot", "A", "B"])

    def _virtual_power(self, mu):
        """mu' r, r = M qdd + h + dV/dq - Q the implicit residual, one scalar of the
        kinetic terms' velocities at qd, mu and qdd (module notes)."""
        s = self.symbols
        q, qd = s["q"], s["qd"]
        Q, dV = self._forces
        power = ca.dot(mu, dV - Q)
        for f, W, _ in self._kinetic_terms:
            at_mu = ca.substitute(f, qd, mu)
            power += (ca.dot(at_mu, W @ ca.substitute(f, qd, s["qdd"]))
                      + ca.jtimes(ca.dot(f, W @ at_mu), q, qd)
                      - ca.jtimes(0.5 * ca.dot(f, W @ f), q, mu))
        return power

    def _power_residual(self):
        """(mu, mu' r, r) with the virtual power's common subexpressions eliminated before it
        is differentiated, r its gradient in mu: the residual the derivatives of
        :meth:`point_derivatives` and of :meth:`implicit`'s exact Jacobian come from (about
        half the operations of differentiating M qdd - rhs, equal to rounding). Built once
        per model: both callers may ask for it in one run."""
        def build():
            mu = ca.SX.sym("mu", self.nq)
            power = ca.cse(self._virtual_power(mu))
            return mu, power, ca.cse(ca.gradient(power, mu))
        return self._memo(("power_residual",), build)

    def point_derivatives(self, compiled=True):
        """Per-point Jacobian dr/dz and Hessian d2(mu' r)/dz2 of the implicit residual r,
        z = (q, qd, qdd, tau) (the optimisation's collocation points). Compiled once per
        model structure when asked and a compiler exists, with common subexpressions
        eliminated, in the background when not cached: until the libraries are built they are
        :class:`flexarm.runtime.codegen.Switching` Functions on CasADi's VM (the same values
        to the bit), whose ``map`` switches as a whole.

        Returns
        -------
        (casadi.Function, casadi.Function)
            ``jac(z, p) -> J`` and ``hess(z, mu, p) -> H`` (H symmetric).
        """
        return self._memo(("point_derivatives", bool(compiled)),
                          lambda: self._point_derivatives(compiled))

    def _point_derivatives(self, compiled):
        s = self.symbols
        z = ca.vertcat(s["q"], s["qd"], s["qdd"], s["tau"])
        mu, power, r = self._power_residual()  # both from the virtual power (module notes)
        H = ca.hessian(power, z)[0]
        jac = ca.Function(f"{self.name}_point_jac", [z, s["p"]], [ca.jacobian(r, z)],
                          ["z", "p"], ["J"])
        hess = ca.Function(f"{self.name}_point_hess", [z, mu, s["p"]],
                           [ca.tril2symm(ca.tril(H))], ["z", "mu", "p"], ["H"])
        if not compiled:
            return jac, hess
        # long straight-line code whose compile would dominate a first run: built by detached
        # processes (both at once) while the caller starts on CasADi's VM, the same values to
        # the bit (flexarm.runtime.codegen, module notes)
        return tuple(compile_function(f, background=True, cse=True) for f in (jac, hess))
