"""The one owner of the derived and compiled equations (flexarm.modeling.equations.Equations).

Oracles: central differences of an independent evaluation (numpy's pivoted LU of M and rhs,
not the symbolic solve the ODE is compiled from), the symbolic (uncompiled) Functions, and
runs of the same manoeuvre with the two Newton matrices.
"""

import numpy as np
import pytest

from flexarm import SimulationError, load_model, simulate
from flexarm.modeling.equations import Equations

OFFSET = {"payload.offset": [-0.07, -0.07, 0.0]}  # torsion and bending coupled


@pytest.fixture(scope="module")
def arm():
    return load_model("spherical_rrp", OFFSET)


def random_state(model, rng):
    n, nj = model.nq, model.ntau
    q = rng.uniform(-0.01, 0.01, n)
    q[:nj] = rng.uniform(-1.0, 1.0, nj)
    for j, L in model.chain.prismatic:
        q[j] = rng.uniform(0.2 * L, 0.8 * L)
    return np.concatenate([q, rng.uniform(-1.0, 1.0, n)]), rng.uniform(-10.0, 10.0, nj)


def central_differences(f, z, h):
    """The Jacobian of f at z by central differences of step h, column by column."""
    return np.column_stack([(np.ravel(f(z + h * e)) - np.ravel(f(z - h * e))) / (2 * h)
                            for e in np.eye(z.size)])


def residual(model):
    """The symbolic implicit residual r(z), z = (q, qd, qdd, tau), at the model's values."""
    plain, p, n = model.equations.implicit(compiled=False), model.dynamics.parameter_values, \
        model.nq
    return lambda z: np.array(plain(z[:n], z[n:2 * n], z[2 * n:3 * n], z[3 * n:], p)).ravel()


def accurate_ode(model):
    """xdot from M and rhs solved by numpy's pivoted LU (M is ill-conditioned: joint inertias
    of kg m^2 beside modal masses of grams, so the symbolic solve's rounding, about 1e-8
    relative, would swamp differences of step 1e-5)."""
    eq, p = model.equations, model.dynamics.parameter_values
    n = model.nq

    def f(x, u):
        M = np.array(eq.parametric["mass_matrix"](x[:n], p))
        rhs = np.array(eq.parametric["bias"](x[:n], x[n:], u, p)).ravel()
        return np.concatenate([x[n:], np.linalg.solve(M, rhs)])
    return f


@pytest.mark.parametrize("compiled", [pytest.param(True, marks=pytest.mark.slow), False])
def test_exact_jacobian_equals_central_differences(arm, compiled, rng):
    """A = d(xdot)/dx against central differences of step 1e-5 (truncation h^2 |f'''| and
    rounding eps |f| / h both near 1e-10 of the largest entry): agreement to 1e-7 of each
    column's largest entry; a wrong block (e.g. a missing dM/dq qdd term) is off by O(1).

    B = d(xdot)/dtau is exactly linear in tau, so central differences of any step s have no
    truncation error, only rounding: each xdot is rounded to about eps |xdot| (|xdot| reaches
    1e7 m/s^2 at these deformations), so the differences err by at most 10 eps |xdot| / s
    (a factor 10 for the solve's own rounding, which depends on the BLAS kernel). A step of
    1e3 (N m or N) keeps that near 1e-11. The exact B comes from the symbolic solve of M,
    whose forward error is bounded by cond(M) eps |B| (M mixes kg m^2 joint inertias with
    gram modal masses: cond(M) near 2e7). The two bounds together are the tolerance."""
    f = accurate_ode(arm)
    x, u = random_state(arm, rng)
    A, B = (np.array(v) for v in arm.equations.jacobian(compiled)(
        x, u, arm.dynamics.parameter_values))
    h = 1e-5
    A_fd = central_differences(lambda xv: f(xv, u), x, h)
    scale = np.abs(A_fd).max()
    assert np.abs(A - A_fd).max() < 1e-7 * scale
    s, eps = 1e3, np.finfo(float).eps
    ends = [(f(x, u + s * e), f(x, u - s * e)) for e in np.eye(u.size)]
    B_fd = np.column_stack([(up - down) / (2 * s) for up, down in ends])
    rounding = 10 * eps * max(np.abs(v).max() for pair in ends for v in pair) / s
    M = np.array(arm.equations.parametric["mass_matrix"](x[:arm.nq],
                                                          arm.dynamics.parameter_values))
    solve = np.linalg.cond(M) * eps * np.abs(B_fd).max()
    assert np.abs(B - B_fd).max() < solve + rounding
    n = arm.nq
    assert np.array_equal(A[:n], np.hstack([np.zeros((n, n)), np.eye(n)]))


@pytest.mark.slow  # compiles the residual's exact Jacobian once (about a minute, then cached)
def test_implicit_jacobian_equals_central_differences(arm, rng):
    """The compiled residual's exact Jacobian (the one IDAS uses): the residual M qdd - rhs
    has no solve, so central differences of step 1e-6 agree to 1e-8 of the largest entry
    (truncation and rounding near 1e-10)."""
    import casadi as ca

    eq, p = arm.equations, arm.dynamics.parameter_values
    n, nj = arm.nq, arm.ntau
    x, u = random_state(arm, rng)
    qdd = rng.uniform(-5.0, 5.0, n)
    res = eq.implicit(compiled=True, jacobian="exact")
    z = np.concatenate([x, qdd, u])
    zs = ca.MX.sym("z", z.size)
    r = res(zs[:n], zs[n:2 * n], zs[2 * n:3 * n], zs[3 * n:], p)
    J = np.array(ca.Function("J", [zs], [ca.jacobian(r, zs)])(z))
    J_fd = central_differences(residual(arm), z, 1e-6)
    assert J.shape == (n, 3 * n + nj)
    assert np.abs(J - J_fd).max() < 1e-8 * np.abs(J_fd).max()


def test_compiled_and_symbolic_ode_agree_and_compilation_is_an_argument(arm, rng):
    """compiled=False gives the SX Functions themselves (no monkeypatching to switch the
    compiler off); the compiled ODE equals them to rounding (1e-9 of the largest entry: the
    same expressions, C instead of the VM, with the ill-conditioned solve's rounding)."""
    eq, p = arm.equations, arm.dynamics.parameter_values
    assert eq.ode(compiled=False) is eq.parametric["ode"]
    assert eq.implicit(compiled=False) is eq.parametric["implicit"]
    x, u = random_state(arm, rng)
    plain = np.array(eq.ode(compiled=False)(x, u, p)).ravel()
    for jacobian in ("differences", "stiff"):  # "exact": the slow tests above
        fast = np.array(eq.ode(compiled=True, jacobian=jacobian)(x, u, p)).ravel()
        assert np.abs(fast - plain).max() < 1e-9 * np.abs(plain).max()
    assert eq.ode() is eq.ode()  # built and loaded once
    # the energies every recorded sample evaluates: compiled equals SX to 1e-12 of the
    # largest (no solve in them: only the C compiler's reassociation)
    q, qd = x[:arm.nq], x[arm.nq:]
    assert eq.energy(compiled=False) is eq.parametric["energy"]
    plain = np.array([float(v) for v in eq.energy(compiled=False)(q, qd, p)])
    fast = np.array([float(v) for v in eq.energy()(q, qd, p)])
    assert np.abs(fast - plain).max() <= 1e-12 * np.abs(plain).max()
    assert eq.energy() is eq.energy()
    with pytest.raises(ValueError, match="jacobian must be one of"):
        eq.ode(jacobian="broyden")


def test_the_compiled_per_point_derivatives_equal_the_virtual_machines_to_the_bit(rng, cache):
    """The optimisation's per-point derivatives compiled (the plain flags: for this CPU,
    without contraction) equal the VM's to the bit, so its NLPs, whose IPOPT paths move with
    rounding, see the same numbers compiled or not (problem size decides). Oracle: the VM
    Functions on 20 random points (states, accelerations, inputs and multipliers). The
    rigid planar arm, whose derivatives (19k instructions for the Hessian) compile in
    seconds; with modes they take a minute or more (the spherical arm with one mode per
    field: 222 s for the Jacobian's register allocation), and the same held on four
    bundled models, measured. In an empty cache of its own, the plain build done here in
    the foreground (the background builders' last stage, at the lowest priority, would wait
    for the suite's other worker): point_derivatives then loads those libraries from the
    cache, as every run after a first one does."""
    from flexarm.runtime.codegen import compile_function, compiler

    model = load_model("planar_rp", {"link2.modes.bending": 0})
    eq, p = model.equations, model.dynamics.parameter_values
    jac_v, hess_v = eq.point_derivatives(False)
    for f in (jac_v, hess_v):
        compile_function(f, cse=True)  # as the background builder's plain stage
    jac_c, hess_c = eq.point_derivatives(True)
    for f in (jac_c, hess_c):  # loaded from the cache
        assert f.is_a("External") == (compiler() is not None)
    N = 20
    points = []
    for _ in range(N):
        x, u = random_state(model, rng)
        points.append(np.concatenate([x, rng.uniform(-50.0, 50.0, model.nq), u]))
    Z = np.array(points).T
    mu = rng.normal(size=(model.nq, N))
    P = np.tile(p[:, None], (1, N))
    assert np.array_equal(np.array(jac_c.map(N)(Z, P)), np.array(jac_v.map(N)(Z, P)))
    H_c, H_v = np.array(hess_c.map(N)(Z, mu, P)), np.array(hess_v.map(N)(Z, mu, P))
    assert np.array_equal(H_c, H_v) and np.abs(H_v).max() > 0


def test_the_per_point_derivatives_are_the_residuals(arm, rng):
    """The per-point Jacobian and Hessian the optimisation gives IPOPT, built from the virtual
    power mu' r (equations module notes), against two independent oracles of the implicit
    residual r = M qdd - rhs (M the symbolic Hessian of T): CasADi's own Jacobian of r and
    Hessian of mu' r, equal to 1e-12 of the largest entry (two exact formulas, no solve: the
    difference is rounding, measured 2e-16), and central differences of r and of J' mu,
    step 1e-6, within 1e-7 of the largest entry (truncation h^2 f''' ~ 1e-12, rounding
    eps |f| / h ~ 1e-10). On the paper's arm with its offset payload (every mode, bending and
    torsion coupled, damped), at three random points."""
    import casadi as ca

    eq, p = arm.equations, arm.dynamics.parameter_values
    n, nj = arm.nq, arm.ntau
    jac, hess = eq.point_derivatives(compiled=False)
    s = eq.symbols
    z = ca.vertcat(s["q"], s["qd"], s["qdd"], s["tau"])
    mu = ca.SX.sym("mu", n)
    r = eq.parametric["implicit"](s["q"], s["qd"], s["qdd"], s["tau"], s["p"])
    J_oracle = ca.Function("J", [z, s["p"]], [ca.jacobian(r, z)])
    H_oracle = ca.Function("H", [z, mu, s["p"]], [ca.hessian(ca.dot(mu, r), z)[0]])
    Jt_mu = ca.Function("Jt_mu", [z, mu, s["p"]], [ca.jacobian(r, z).T @ mu])
    g, h = residual(arm), 1e-6
    for _ in range(3):
        x, u = random_state(arm, rng)
        zv = np.concatenate([x, rng.uniform(-50.0, 50.0, n), u])
        m = rng.normal(size=n)
        J, H = np.array(jac(zv, p)), np.array(hess(zv, m, p))
        assert J.shape == (n, 3 * n + nj) and H.shape == (3 * n + nj, 3 * n + nj)
        assert np.abs(J - np.array(J_oracle(zv, p))).max() <= 1e-12 * np.abs(J).max()
        assert np.abs(H - np.array(H_oracle(zv, m, p))).max() <= 1e-12 * np.abs(H).max()
        J_fd = central_differences(g, zv, h)
        H_fd = central_differences(lambda v: np.array(Jt_mu(v, m, p)), zv, h)
        assert np.abs(J - J_fd).max() < 1e-7 * np.abs(J).max()
        assert np.abs(H - H_fd).max() < 1e-7 * np.abs(H).max()


def test_models_of_one_structure_share_their_equations(arm):
    """equations_for keys the derivation on the structure (the file with its values blanked):
    a changed payload, two loads of the same file and a changed modulus share one Equations
    (the values stay symbolic); a changed mode count is another structure. The shared one
    evaluates each model at its own values: the mass matrices differ by the payload."""
    other = arm.with_overrides({"payload.mass": 0.5})
    assert other.equations is arm.equations
    assert isinstance(arm.equations, Equations)
    assert other.dynamics.parameter_values[arm.equations.parameter_names.index(
        "payload.mass")] == 0.5
    a = load_model("planar_rp")
    b = load_model("planar_rp", {"tool.mass": 0.4})
    c = a.with_overrides({"link2.E": 1e11})
    d = load_model("planar_rp", {"link2.modes.bending": 1})
    assert a.equations is b.equations is c.equations
    assert d.equations is not a.equations
    q = np.array([0.2, 0.3] + [0.0] * (a.nq - 2))
    Ma, Mb = np.array(a.dynamics.mass_matrix(q)), np.array(b.dynamics.mass_matrix(q))
    assert np.abs(Ma - Mb).max() > 1e-3


def stiff_and_exact(model, x, u):
    eq, p = model.equations, model.dynamics.parameter_values
    z = np.zeros(x.size)
    stiff = [np.array(v) for v in eq.ode(jacobian="stiff").jacobian()(x, u, p, z)[:2]]
    exact = [np.array(v) for v in eq.jacobian(compiled=False)(x, u, p)]
    return stiff, exact


def test_the_stiff_newton_matrix_is_the_jacobian_at_rest_in_equilibrium(arm, rng):
    """The stiff part leaves out only terms that vanish at rest in static equilibrium
    (h and its derivatives are quadratic and linear in qd, dM/dq qdd needs qdd != 0): there
    it equals the exact Jacobian to rounding (1e-9 of the largest entry; the rounding of the
    two solves). Away from rest it differs (by about 1e-3 of the largest entry on the
    paper's arm), so the test can fail."""
    from flexarm.modeling.linearize import static_input

    q = arm.static_equilibrium(np.r_[0.3, 0.5, 0.45, np.zeros(arm.nq - 3)])
    x, u = np.r_[q, np.zeros(arm.nq)], static_input(arm, q)
    (As, Bs), (A, B) = stiff_and_exact(arm, x, u)
    assert np.abs(As - A).max() < 1e-9 * np.abs(A).max()
    assert np.abs(Bs - B).max() < 1e-9 * np.abs(B).max()
    moving, tau = random_state(arm, rng)
    (As, _), (A, _) = stiff_and_exact(arm, moving, tau)
    assert np.abs(As - A).max() > 1e-6 * np.abs(A).max()


@pytest.mark.slow  # compiles the exact Jacobians once (minutes on a cold cache)
@pytest.mark.parametrize("integrator", ["cvodes", "idas"])
def test_every_newton_matrix_gives_the_same_run(arm, integrator):
    """The Newton matrix changes how the integrator converges, not what it converges to
    (the error test is the same): 0.6 s of the paper's PTP with each agrees to 1e-5 of the
    tip deflection's peak (the runs' own error at rtol 1e-8 is below 1e-7 of it; a wrong
    matrix fails to converge or drifts by far more)."""
    from flexarm.studies.ptp import build_ptp

    model, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", OFFSET)
    runs = [simulate(model, spec["start"], 0.6, 0.01, controller=ctrl, integrator=integrator,
                     rtol=1e-8, atol=1e-10, jacobian=j)
            for j in ("differences", "exact", "stiff")]
    assert all(r.status == "ok" for r in runs)
    assert [r.stats["jacobian"] for r in runs] == ["differences", "exact", "stiff"]
    for key in ("u", "v", "phi"):
        a = runs[0].tip[key]
        for other in runs[1:]:
            assert np.abs(a - other.tip[key]).max() < 1e-5 * np.abs(a).max()


def test_an_unknown_jacobian_is_one_sentence(arm):
    with pytest.raises(SimulationError, match="jacobian must be one of exact, differences, "
                                              "stiff"):
        simulate(arm, [0.0, 0.0, 0.4], 0.1, 0.01, jacobian="broyden")


@pytest.mark.parametrize("name", sorted(__import__("flexarm.runtime.resources", fromlist=["x"])
                                        .bundled_files("models")))
def test_accelerations_equal_a_pivoted_lu_solve_on_every_bundled_model(name, rng):
    """qdd = M^-1 rhs (the symbolic LDL^T solve, SX and compiled) against numpy's pivoted LU
    of the same M and rhs at random states. Both are backward stable; the measured gap is
    1e-13 of the largest acceleration on the paper's arm (cond(M) ~ 1e7), so 1e-11 holds
    with margin (the expanded solve used before gave 2e-10 at a state of the offset arm)."""
    model = load_model(name)
    eq, p = model.equations, model.dynamics.parameter_values
    n = model.nq
    fast = eq.ode(jacobian="stiff")
    for _ in range(3):
        x, u = random_state(model, rng)
        M = np.array(eq.parametric["mass_matrix"](x[:n], p))
        rhs = np.array(eq.parametric["bias"](x[:n], x[n:], u, p)).ravel()
        ref = np.linalg.solve(M, rhs)
        for f in (eq.ode(compiled=False), fast):
            qdd = np.array(f(x, u, p)).ravel()[n:]
            assert np.abs(qdd - ref).max() < 1e-11 * np.abs(ref).max()


@pytest.mark.parametrize("name", sorted(__import__("flexarm.runtime.resources", fromlist=["x"])
                                        .bundled_files("models")))
def test_the_assembled_mass_matrix_is_the_hessian_of_the_kinetic_energy(name, rng):
    """The ODE's M_ode is assembled as sum A^T W A from the velocities' Jacobians
    (energies.kinetic_terms); the oracle is d2T/dqd2 of the same kinetic energy by CasADi's
    AD (the M of the implicit residual), on random states of every bundled model: equal to
    1e-12 of M's largest entry (measured below 1e-15: the two differ only in rounding, while
    leaving out any one term changes M by 5e-7 of its largest entry or more, measured on
    every bundled model). The accelerations built on it are checked against a pivoted LU of
    the Hessian's M above."""
    import casadi as ca

    model = load_model(name)
    s = model.equations.symbols
    both = ca.Function("both", [s["q"], s["p"]], [s["M_ode"], s["M"]])
    for _ in range(5):
        x, _ = random_state(model, rng)
        M, H = (np.array(v) for v in both(x[:model.nq], model.dynamics.parameter_values))
        assert np.abs(M - H).max() < 1e-12 * np.abs(H).max()


UNDAMPED = {"link3.structural_damping": 0.0}


def test_undamped_modes_integrate_with_adams_and_agree_with_bdf():
    """Without structural damping simulate's default method is Adams (its docstring: the
    paper's undamped PTP 1.4 s against BDF's 2.1 s), with damping BDF. The oracle is the
    other method family on the same run at tight tolerances: 0.3 s of the undamped paper
    PTP with Adams and with BDF agree to 1e-5 of each tip field's peak (measured 1e-9 in u
    and v and 1.8e-6 in phi, the twist ringing at 4.3 kHz, at rtol 1e-9), and each run
    records the method it used."""
    from flexarm.studies.ptp import build_ptp

    model, ctrl, spec = build_ptp("spherical_rrp", "lqi_paper", UNDAMPED)
    auto, bdf = (simulate(model, spec["start"], 0.3, 0.005, controller=ctrl, rtol=1e-9,
                          atol=1e-11, method=m) for m in (None, "bdf"))
    assert auto.stats["method"] == "adams" and bdf.stats["method"] == "bdf"
    # the option reached CVODES: Adams steps differently (measured 12083 against 15961)
    assert auto.stats["nsteps"] < 0.9 * bdf.stats["nsteps"]
    assert auto.status == bdf.status == "ok"
    for key in ("u", "v", "phi"):
        a = bdf.tip[key]
        assert np.abs(auto.tip[key] - a).max() < 1e-5 * np.abs(a).max()
    damped, _, spec = build_ptp("spherical_rrp", "lqi_paper")
    assert simulate(damped, spec["start"], 0.01, 0.005).stats["method"] == "bdf"
    assert simulate(model, spec["start"], 0.01, 0.005, integrator="idas").stats["method"] \
        == "bdf"


@pytest.mark.parametrize("kwargs, needle", [
    ({"method": "rk4"}, "method must be one of bdf, adams, not 'rk4'"),
    ({"method": "adams", "integrator": "idas"}, "IDAS integrates with BDF only")])
def test_a_bad_method_is_one_sentence(arm, kwargs, needle):
    with pytest.raises(SimulationError, match=needle):
        simulate(arm, [0.0, 0.0, 0.4], 0.1, 0.01, **kwargs)
