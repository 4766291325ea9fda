"""Problem and method apart, closed-loop robust designs, user terms, moving ends and minimum
time with a residual bound: small problems, each checked against an independent oracle."""

import numpy as np
import pytest
import scipy.linalg

from flexarm import (Collocation, MultipleShooting, Objective, PTPProblem, Term, linearize,
                     load_controller, load_model, lqi)
from flexarm.modeling.linearize import static_input
from flexarm.optimize import Limits, OptimizationError, optimize_ptp
from flexarm.optimize.verify import replay

START, TARGET = [0.0, 0.0, 0.2], [np.pi / 4, np.pi / 6, 0.4]
ONE_MODE = {"link3.modes.bending": 1, "link3.modes.torsion": 1}
RIGID = {"link3.modes.bending": 0, "link3.modes.torsion": 0}
OFFSET = {"payload.offset": [0.0, -0.05, 0.0]}
# T / N = 16.7 ms: the paper's LQI sampled so is stable on this arm (spectral radius 0.95;
# at 25 ms it is 1.09)
T_CL, N_CL = 0.6, 36


def paper_lqi(model):
    paper = load_controller("lqi_paper")
    return lqi(model, TARGET, paper["Q"], paper["R"])


@pytest.fixture(scope="module")
def closed_loop():
    """One feedforward for a centred and an offset payload, each under its own LQI inside the
    NLP (mean vibration)."""
    base = load_model("spherical_rrp", ONE_MODE)
    models = [base, base.with_overrides(OFFSET)]
    ctrls = [paper_lqi(m) for m in models]
    problem = PTPProblem(models, START, TARGET, T_CL, Objective(effort=1.0, vibration=10.0),
                         feedback=ctrls)
    traj = problem.solve(Collocation(N_CL))
    return models, ctrls, traj


def test_the_sampled_loops_spectral_radius_is_the_hand_built_ones():
    """PTPProblem.sampled_spectral_radius builds the loop from the law's CasADi Jacobians;
    the oracle here builds it by hand from the LQI's gain K (rigid: joints and rates fed
    back, integrals of the joint errors), python-control's linearisation and SciPy's expm:
    equal to 1e-9. 16.7 ms is stable and 1/12 s is not, which the problem refuses."""
    model = load_model("spherical_rrp", ONE_MODE)
    ctrl = paper_lqi(model)
    problem = PTPProblem(model, START, TARGET, 1.0, feedback=ctrl)
    q = model.static_equilibrium(np.r_[TARGET, np.zeros(model.nq - 3)])
    sys = linearize(model, q, tau=static_input(model, q))
    A, B = np.asarray(sys.A), np.asarray(sys.B)
    nx, nj = A.shape[0], 3
    S = np.zeros((6, nx))
    S[np.arange(6), ctrl.index] = 1
    Kx, Kz = ctrl.K[:, :6], ctrl.K[:, 6:]
    for h in (T_CL / N_CL, 1 / 12):
        E = scipy.linalg.expm(np.block([[A, B], [np.zeros((nj, nx + nj))]]) * h)
        Ad, Bd = E[:nx, :nx], E[:nx, nx:]
        C = np.zeros((nj, nx))
        C[:, :nj] = np.eye(nj)
        F = np.block([[Ad - Bd @ Kx @ S, -Bd @ Kz], [h * C, np.eye(nj)]])
        expected = np.abs(np.linalg.eigvals(F)).max()
        assert problem.sampled_spectral_radius(h) == pytest.approx(expected, rel=1e-9)
    assert problem.sampled_spectral_radius(T_CL / N_CL) < 1 < problem.sampled_spectral_radius(1 / 12)
    with pytest.raises(OptimizationError, match="unstable on the linearisation"):
        problem.solve(Collocation(12))


@pytest.mark.slow
def test_the_closed_loop_replay_agrees_with_the_nlp(closed_loop):
    """CVODES (rtol = atol = 1e-10) with each case's LQI sampled at the input intervals,
    following the nominal path with the optimised feedforward (flexarm.simulate, not the
    NLP's equations): at the interval ends the joints agree within 5e-4 rad or m and the tip
    within 2e-4 m (measured 8e-5 and 4e-5: collocation error of 3 Radau points per 16.7 ms),
    the inputs the law applies within 1 % of their peak (measured 0.2 %), and every case ends
    within 5e-4 of its own target equilibrium (the nominal is constrained to it, the offset
    one only pays for what it keeps: measured 1e-5 and 9e-5)."""
    models, ctrls, traj = closed_loop
    assert traj.status == "ok", traj.message
    assert traj.closed_loop and len(traj.applied) == 2
    for i, (m, c) in enumerate(zip(models, ctrls)):
        rep = replay(m, traj, index=i, feedback=c)
        assert rep.status == "ok", rep.message
        g = rep.metrics["grid_error"]
        assert g["joints"] < 5e-4 and max(g["u"], g["v"]) < 2e-4, g
        N = traj.tau.shape[0]
        applied = rep.tau[::10][:N]  # 10 output samples per interval
        assert np.abs(applied - traj.applied[i]).max() < 1e-2 * np.abs(traj.applied[i]).max()
        assert rep.metrics["end_error"] < 5e-4
    assert np.abs(traj.applied[0] - traj.applied[1]).max() > 0.1  # the loops really differ


def test_a_closed_loop_trajectory_file_keeps_its_loop(closed_loop, tmp_path):
    """The applied inputs, their times and the loop survive save and load, so that a replay
    from the file closes the same loop."""
    from flexarm import Trajectory

    *_, traj = closed_loop
    back = Trajectory.load(traj.save(tmp_path / "cl.npz"))
    assert back.closed_loop and back.loop == traj.loop == "sampled"
    assert back.metadata["end_rest"] == "nominal"
    np.testing.assert_allclose(back.applied_t, traj.t[:-1])
    for a, b in zip(back.applied, traj.applied):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_the_continuous_closed_loop_replay_agrees_with_the_nlp():
    """loop="continuous": the law at every collocation point (Hermite reference of the nominal
    nodes, as trajectory_reference gives it to simulate), its integrals collocated; replayed
    by CVODES (rtol = atol = 1e-10) with the continuous LQI. At the interval ends the joints
    agree within 3e-5 rad or m and the tip within 1e-4 m (measured 6e-6 and 3e-5, ten times
    closer than the sampled loop: no forward Euler), the inputs at the collocation points
    inside the intervals within 1 % of their peak (measured 0.14 %; the replay's output is
    interpolated linearly; at an interval's end the NLP's law has that interval's
    feedforward, the replay's the next one's), every case within 5e-4 of its own target
    equilibrium (measured 4e-6 and 8e-5)."""
    base = load_model("spherical_rrp", ONE_MODE)
    models = [base, base.with_overrides(OFFSET)]
    ctrls = [paper_lqi(m) for m in models]
    traj = PTPProblem(models, START, TARGET, T_CL, Objective(effort=1.0, vibration=10.0),
                      feedback=ctrls, loop="continuous").solve(Collocation(N_CL))
    assert traj.status == "ok", traj.message
    assert traj.loop == "continuous" and traj.applied[0].shape == (3 * N_CL, 3)
    where = traj.applied_t * N_CL / T_CL
    inside = where - np.floor(where + 1e-9) > 1e-6
    for i, (m, c) in enumerate(zip(models, ctrls)):
        rep = replay(m, traj, index=i, feedback=c)
        assert rep.status == "ok", rep.message
        g = rep.metrics["grid_error"]
        assert g["joints"] < 3e-5 and max(g["u"], g["v"]) < 1e-4, g
        t, tau = np.asarray(rep.t), np.asarray(rep.tau)
        ours = np.array([np.interp(traj.applied_t[inside], t, tau[:, j]) for j in range(3)]).T
        peak = np.abs(traj.applied[i]).max()
        assert np.abs(ours - traj.applied[i][inside]).max() < 1e-2 * peak
        assert rep.metrics["end_error"] < 5e-4


def test_a_continuous_loop_needs_collocation():
    model = load_model("spherical_rrp", RIGID)
    problem = PTPProblem(model, START, TARGET, 1.0, feedback=paper_lqi(model),
                         loop="continuous")
    with pytest.raises(OptimizationError, match="cannot hold a continuous feedback law"):
        problem.solve(MultipleShooting(8))
    with pytest.raises(OptimizationError, match="loop takes one of"):
        PTPProblem(model, START, TARGET, 1.0, feedback=paper_lqi(model), loop="digital")


@pytest.mark.slow
def test_the_closed_loop_design_beats_the_open_loop_one_on_the_offset_payload(closed_loop):
    """The same problem without the feedback in the NLP (one open-loop input for both
    payloads), its input then tracked by the same LQI: the closed-loop design's offset case
    rings less after T (its replay's residual below the open-loop design's tracked by the
    LQI, u and v)."""
    from flexarm.optimize.verify import track

    models, ctrls, traj = closed_loop
    open_loop = optimize_ptp(models[0], START, TARGET, T=T_CL, N=N_CL, models=models,
                             objective=Objective(effort=1.0, vibration=10.0))
    assert open_loop.status == "ok", open_loop.message
    ours = replay(models[1], traj, index=1, feedback=ctrls[1]).metrics["residual_tip"]
    theirs = track(models[1], ctrls[1].sampled(T_CL / N_CL), open_loop,
                   index=1).metrics["residual_tip"]
    assert ours["u"] < theirs["u"] and ours["v"] < theirs["v"], (ours, theirs)


@pytest.mark.slow
def test_a_closed_loop_design_over_identical_cases_is_the_nominal_one():
    """Two identical arms, each under the LQI inside the NLP, sharing the feedforward: the
    nominal arm follows its own path exactly, so its feedback is zero, the second arm is
    the first, and the feedforward must be the open-loop single-arm optimum. Two identical
    cases make the equality constraints linearly dependent, so IPOPT at its default tolerance
    (1e-6, scaled) stops up to 3e-4 of the input's size away (measured), hence 1e-10. The
    single design's modes may end anywhere within the rest band
    (REST_BAND, 1e-3 of their scale) where the second arm's energy left pulls the pair towards
    exact rest, so the inputs agree to a few times REST_BAND of their size (3x)."""
    from flexarm.optimize.problem import REST_BAND

    model = load_model("spherical_rrp", ONE_MODE)
    kw = dict(T=T_CL, N=N_CL, objective=Objective(effort=1.0, vibration=10.0),
              ipopt_options={"ipopt.tol": 1e-10, "ipopt.acceptable_iter": 0})
    single = optimize_ptp(model, START, TARGET, **kw)
    both = optimize_ptp(model, START, TARGET, models=[model, model],
                        feedback=paper_lqi(model), **kw)
    assert single.status == both.status == "ok", both.message
    scale = np.abs(single.tau).max()
    np.testing.assert_allclose(both.tau, single.tau, atol=3 * REST_BAND * scale)
    np.testing.assert_allclose(both.applied[0], single.tau, atol=3 * REST_BAND * scale)


@pytest.mark.slow
def test_a_user_term_equal_to_the_built_in_effort_gives_its_optimum():
    """The effort term written by the user, Term(tau / tau_max) over the path, is integrated
    by the collocation quadrature: on a piecewise-constant input that is exactly the built-in
    h sum |tau / tau_max|^2 (the weights B sum to one). Same optimum: inputs equal to 1e-6 of
    their size (rigid arm, so the NLP is small); and with multiple shooting (trapezoid on the
    nodes: the last interval's input counted at both its ends, so not the same sum; checked
    only to converge)."""
    model = load_model("spherical_rrp", RIGID)
    limits = Limits(tau=(60.0, 60.0, 80.0), rate=(2.0, 2.0, 1.0))
    tau_max = np.array(limits.tau)
    built_in = optimize_ptp(model, START, TARGET, T=1.0, N=8, limits=limits,
                            objective=Objective(effort=1.0, vibration=0.0))
    user = Objective(effort=0.0, vibration=0.0,
                     terms=[Term(lambda v: v["tau"] / tau_max, weight=1.0, name="my effort")])
    mine = PTPProblem(model, START, TARGET, 1.0, user, limits).solve(Collocation(8))
    assert built_in.status == mine.status == "ok"
    np.testing.assert_allclose(mine.tau, built_in.tau, atol=1e-6 * np.abs(built_in.tau).max())
    ms = PTPProblem(model, START, TARGET, 1.0, user, limits).solve(MultipleShooting(8))
    assert ms.status == "ok", ms.message


def test_a_moving_target():
    """A target with joint rates (not rest): the NLP ends with those rates, and the CVODES
    replay of the open-loop input reaches them (within 1e-3 rad/s on the rigid arm: measured
    ~1e-6). A Term taken elsewhere than on the path or at the end is refused."""
    model = load_model("spherical_rrp", RIGID)
    limits = Limits(tau=(60.0, 60.0, 80.0), rate=(2.0, 2.0, 1.0))
    target = {"q": TARGET, "qd": [0.3, 0.0, -0.1]}
    traj = optimize_ptp(model, START, target, T=1.0, N=8, limits=limits,
                        objective=Objective(effort=1.0, vibration=0.0, smoothness=0.0))
    assert traj.status == "ok", traj.message
    np.testing.assert_allclose(traj.qd[-1, :3], [0.3, 0.0, -0.1], atol=1e-8)
    rep = replay(model, traj, hold=0.01)
    at_T = np.argmin(np.abs(rep.t - traj.T))
    np.testing.assert_allclose(rep.qd[at_T, :3], [0.3, 0.0, -0.1], atol=1e-3)
    with pytest.raises(OptimizationError, match="'path' or 'end'"):
        Term(lambda v: v["tau"], at="start")


@pytest.mark.slow
def test_minimum_time_with_a_residual_bound_is_minimal():
    """T free, a time weight, and the residual vibration bounded: the arm (one mode per
    plane) ends with its joints at the target and at most 1e-4 J left to ring. IPOPT's T* is
    minimal, checked independently: fixed horizons 3 % shorter under the same bound are
    infeasible, 3 % longer feasible. A tighter bound (1e-6 J) needs a longer move."""
    model = load_model("spherical_rrp", ONE_MODE)
    limits = Limits(tau=(40.0, 40.0, 150.0), rate=(5.0, 5.0, 3.0), T=(0.2, 3.0),
                    residual_energy=1e-4)
    obj = Objective(effort=1e-6, vibration=0.0, smoothness=0.0, time=1.0)
    fast = optimize_ptp(model, START, TARGET, T=None, N=10, limits=limits, objective=obj)
    assert fast.status == "ok", fast.message
    # one attempt each (the ladder's rungs are tested elsewhere; on the infeasible horizon
    # they would add five more attempts): no feasible point in 300 iterations 3 % shorter,
    # the optimum within them 3 % longer
    kw = dict(N=10, limits=limits, objective=Objective(effort=1.0, vibration=0.0, smoothness=0.0),
              ipopt_options={"ipopt.max_iter": 300}, ladder=False)
    assert optimize_ptp(model, START, TARGET, T=0.97 * fast.T, **kw).status == "not_converged"
    assert optimize_ptp(model, START, TARGET, T=1.03 * fast.T, **kw).status == "ok"
    tight = optimize_ptp(model, START, TARGET, T=None, N=10, objective=obj,
                         limits=Limits(tau=limits.tau, rate=limits.rate, T=limits.T,
                                       residual_energy=1e-6), warm_start=fast)
    assert tight.status == "ok" and tight.T > fast.T


def test_bad_problems_are_one_sentence():
    model = load_model("spherical_rrp", RIGID)
    for kw, match in ((dict(horizon="soon"), "positive number of seconds or 'free'"),
                      (dict(horizon="free"), "time weight"),
                      (dict(end_rest="some"), "end_rest"),
                      (dict(end_rest="held"), "for a closed-loop design"),
                      (dict(feedback=[None]), "flexarm controllers"),
                      (dict(feedback=[None, None]), "one controller or one per model"),
                      (dict(target={"q": TARGET, "rate": 1}), "takes 'q'")):
        with pytest.raises(OptimizationError, match=match):
            PTPProblem(model, START, kw.pop("target", TARGET), **kw)
    with pytest.raises(OptimizationError, match="Collocation or a MultipleShooting"):
        PTPProblem(model, START, TARGET, 1.0).solve("collocation")
    with pytest.raises(OptimizationError, match="at rest"):
        PTPProblem(model, START, {"q": TARGET, "qd": [1, 0, 0]}, 1.0,
                   feedback=paper_lqi(model))


def test_run_optimal_ptp_passes_the_callers_ipopt_options():
    """IPOPT's iteration cap reaches the solver: capped at 1 and at 3 iterations, the small
    arm (which needs hundreds from the default guess on this coarse grid) stops there, and
    the result is not "ok"."""
    from flexarm.studies.optimal_ptp import run_optimal_ptp

    kw = dict(overrides={**ONE_MODE}, T=1.0, N=6, limits=Limits(tau=(60.0, 60.0, 80.0)),
              objective=Objective(effort=1.0, vibration=0.0))
    for cap in (1, 3):
        capped = run_optimal_ptp(ipopt_options={"ipopt.max_iter": cap}, **kw)
        assert capped.summary["nlp_iterations"] == cap and capped.summary["status"] != "ok"


def test_run_optimal_ptp_refuses_a_bad_end_before_any_solve():
    """Checked up front, not after a continuation's solve of minutes: one sentence each."""
    from flexarm import FlexarmError
    from flexarm.studies.optimal_ptp import run_optimal_ptp

    for kw, match in ((dict(end_rest="held"), "closed_loop=True"),
                      (dict(end_rest="some", closed_loop=True), "end_rest takes"),
                      (dict(loop="digital", closed_loop=True),
                       "loop takes one of 'sampled', 'continuous'")):
        with pytest.raises(FlexarmError, match=match):
            run_optimal_ptp(overrides={"payload.offset": [0.0, -0.05, 0.0]}, **kw)


@pytest.mark.slow
def test_four_payloads_in_closed_loop_converge():
    """One feedforward for four payloads on a line (0, 1/4, 1/2 and 1 times the paper's
    offset) on the one-mode arm, each under its own LQI inside the NLP (sampled, T / N = 30
    ms), from the centred design: IPOPT must converge and every replay agree with the NLP
    (status "ok"). With IPOPT's default MUMPS pivot tolerance (1e-6) this stopped at the
    150-iteration cap (measured), its Hessian regularised at every step; with 1e-4 it
    converges in 11 iterations (measured)."""
    from flexarm.studies.optimal_ptp import run_optimal_ptp

    offset = np.array([-0.0707, -0.0707, 0.0])
    kw = dict(overrides=ONE_MODE, T=1.5, N=50)
    centred = run_optimal_ptp(**kw)
    assert centred.summary["status"] == "ok", centred.summary["message"]
    robust = run_optimal_ptp(**kw, robust="mean", closed_loop=True, end_rest="nominal",
                             objective=Objective(terminal=1e4, twist_length=1.0),
                             warm_start=centred.trajectory,
                             ipopt_options={"ipopt.max_iter": 150},
                             cases=[{"payload.offset": list(f * offset)}
                                    for f in (0.0, 1.0, 0.5, 0.25)])
    assert robust.summary["status"] == "ok", robust.summary["message"]
    assert [c["status"] for c in robust.summary["case_results"]] == ["ok"] * 4
