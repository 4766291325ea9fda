"""Trajectory optimisation converges on any arm from the default guess: the bundled models'
controller-file manoeuvres and two arms written here (a flexible first link carrying a rigid
link; a rigid link carrying a flexible twisting last link with an offset payload), on a coarse
grid (N = 20) and on the default one, each confirmed by its CVODES replay (:func:`verify`,
an independent integrator of the same equations: the NLP's claim is not trusted). A failure
says why, which constraint and when, and what was tried."""

import json

import numpy as np
import pytest

from flexarm import Limits, Objective, load_model, optimize_ptp
from flexarm.optimize import Trajectory
from flexarm.optimize.verify import verify
from flexarm.studies.ptp import build_ptp

FLEX_FIRST = '''
name = "flex_first"
description = "Horizontal 2R arm: a flexible rectangular first link carrying a rigid forearm"
gravity = 9.81

[joints]
names = ["theta1", "theta2"]
types = ["revolute", "revolute"]
convention = "modified"
alpha_deg = [0.0, 0.0]
a = [0.0, 0.0]
d = [0.0, 0.0]
theta_offset_deg = [0.0, 0.0]
damping = [0.2, 0.1]
drive_inertia = [0.05, 0.02]

[link1]
type = "flexible"
axis = "x"
length = 0.5
width = 0.03
height = 0.012
E = 69e9
G = 26e9
density = 2700.0
structural_damping = 1e-4
theory = "euler-bernoulli"
rotation = "small"
shortening = true
quadrature = 8

[link1.modes]
bending = 1
torsion = 0
axial = 0

[link1.names]
bending = ["v1_", "w1_"]

[link2]
type = "rigid"
axis = "x"
length = 0.3
mass = 0.8
com = [0.15, 0.0, 0.0]
inertia = [0.0005, 0.025, 0.025]

[elbow]
attach = "link1"
at = "tip"
mass = 0.4
'''

TWIST_LAST = '''
name = "twist_last"
description = "Horizontal 2R arm: a rigid upper arm carrying a flexible twisting forearm with an offset payload"
gravity = 9.81

[joints]
names = ["theta1", "theta2"]
types = ["revolute", "revolute"]
convention = "modified"
alpha_deg = [0.0, 0.0]
a = [0.0, 0.0]
d = [0.0, 0.0]
theta_offset_deg = [0.0, 0.0]
damping = [0.3, 0.1]
drive_inertia = [0.1, 0.03]

[link1]
type = "rigid"
axis = "x"
length = 0.4
mass = 2.0
com = [0.2, 0.0, 0.0]
inertia = [0.002, 0.11, 0.11]

[link2]
type = "flexible"
axis = "x"
length = 0.5
diameter = 0.025
inner_diameter = 0.02
E = 69e9
G = 26e9
density = 2700.0
structural_damping = 1e-4
theory = "euler-bernoulli"
rotation = "small"
shortening = true
quadrature = 8

[link2.modes]
bending = 1
torsion = 1
axial = 0

[link2.names]
bending = ["v", "w"]
torsion = "phi"

[payload]
attach = "link2"
at = "tip"
mass = 0.5
offset = [0.0, 0.05, 0.0]
inertia = [2e-4, 2e-4, 2e-4]
'''

#: The written arms' manoeuvres: start, target (rad), T (s).
WRITTEN = {"flex_first": ([0.0, 0.0], [np.pi / 2, -np.pi / 4], 1.5),
           "twist_last": ([0.0, 0.0], [np.pi / 3, np.pi / 6], 1.0)}

#: The bundled models with one mode per field (fast), for their controller-file manoeuvres.
FEW_MODES = {
    "spherical_rrp": {"link3.modes.bending": 1, "link3.modes.torsion": 1},
    "planar_rp": {"link2.modes.bending": 1},
    "revolute_prismatic": {"link1.modes.bending": 1, "link2.modes.bending": 1},
    "two_link_flexible": {"link1.modes.bending": 1, "link2.modes.bending": 1},
    "three_r_forearm": {"link3.modes.bending": 1, "link3.modes.torsion": 1},
    "ur5_flexible": {"flexible.forearm_link.modes.bending": 1,
                     "flexible.forearm_link.modes.torsion": 1},
}
#: Bundled arms whose modes the default grid over 1 s does not resolve (the UR5's forearm:
#: 48-66 Hz against 16 Hz for omega h <= 1 at h = 10 ms): their tip is checked as on a
#: coarse grid (the joints agree, and verify names the unresolved modes and by how much).
UNRESOLVED_AT_DEFAULT = {"ur5_flexible"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    folder = tmp_path_factory.mktemp("arms")
    paths = {}
    for name, text in (("flex_first", FLEX_FIRST), ("twist_last", TWIST_LAST)):
        paths[name] = folder / f"{name}.toml"
        paths[name].write_text(text)
    return paths


def _bundled(name):
    model, _, spec = build_ptp(name, None, FEW_MODES[name])
    return model, spec["start"], spec["target"], 1.0  # a short horizon: 1 s


def _converges_and_agrees(model, start, target, T, N, coarse=False):
    """IPOPT converges from the default guess, at the first attempt (the problem is well
    scaled and the guess consistent: no rung of the ladder is needed), and the CVODES replay
    agrees with the NLP.

    On the default grid: within verify's default tolerance (joints 1e-3 rad or m at the
    interval ends, tip deformation 10 % of its peak), the tolerance a user's result must
    meet. On a coarse grid (N = 20 over 1 to 1.5 s, intervals of 50 to 75 ms) Radau
    collocation damps the modes it does not resolve (omega h > 1: a 30 Hz bending mode has
    omega h of about 10) where the arm rings on after each step of the input; the NLP is
    Radau's own integration of its input (test_the_coarse_nlp_is_radau_of_its_own_input), so
    the tip may disagree by more, and verify must then name the unresolved modes and say by
    how much; the joints, slow and resolved, must still agree within 1e-3."""
    traj = optimize_ptp(model, start, target, T=T, N=N)
    assert traj.status == "ok", traj.message
    assert len(traj.attempts) == 1 and traj.attempts[0]["return_status"] == "Solve_Succeeded", \
        traj.attempts
    check = verify(model, traj)
    if coarse:
        assert check.replay.status == "ok", check.replay.message
        assert check.agreement["joints"] <= 1e-3, check.message
        rel = check.agreement["tip_relative"]
        assert all(np.isfinite(v) for v in rel.values())
        if max(rel.values()) > check.agreement["tolerance"]["tip"]:
            assert check.agreement["unresolved_modes_hz"], check.message
            assert "resolve modes up to" in check.message and "%" in check.message
    else:
        assert check.status == "ok", check.message
    return traj


@pytest.mark.parametrize("name", sorted(WRITTEN))
def test_a_written_arm_converges_on_a_coarse_grid(written, name):
    model = load_model(written[name])
    _converges_and_agrees(model, *WRITTEN[name], N=20, coarse=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(WRITTEN))
def test_a_written_arm_converges_on_the_default_grid(written, name):
    model = load_model(written[name])
    _converges_and_agrees(model, *WRITTEN[name], N=100)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow)
                                  if n == "revolute_prismatic" else n for n in sorted(FEW_MODES)])
def test_a_bundled_manoeuvre_converges_on_a_coarse_grid(name):
    """(revolute_prismatic is slow: 8 coordinates, 480 collocation points to compile.)"""
    _converges_and_agrees(*_bundled(name), N=20, coarse=True)


def test_the_coarse_nlp_is_radau_of_its_own_input():
    """The coarse grid's tip disagreement is the grid's, not a mismatch of how the NLP and
    the replay hold the input: the NLP's node states equal CasADi's own Radau integrator
    (3 points, one finite element per interval: the NLP's scheme) applied to the NLP's
    piecewise-constant input, interval by interval from the NLP's start, to IPOPT's
    tolerance (its constraint violation below 1e-6 in units of each state's scale, which
    can grow over the 20 intervals by the stable modes' amplification of at most 1: 1e-5
    of the peak tip deformation, with margin), while CVODES on the same input, in the
    same loop, differs by the unresolved modes' ringing (by 100x more), which verify
    reports."""
    import casadi as ca

    from flexarm.modeling.outputs import tip_deformation

    model, start, target, T = _bundled("planar_rp")
    N = 20
    traj = optimize_ptp(model, start, target, T=T, N=N)
    assert traj.status == "ok", traj.message
    n, h = model.nq, T / N
    x, u = ca.SX.sym("x", 2 * n), ca.SX.sym("u", model.ntau)
    ode = {"x": x, "p": u, "ode": model.equations.parametric["ode"](
        x, u, ca.DM(model.dynamics.parameter_values))}
    radau = ca.integrator("radau", "collocation", ode, 0, h, {
        "number_of_finite_elements": 1, "interpolation_order": 3,
        "collocation_scheme": "radau"})
    cvodes = ca.integrator("cvodes", "cvodes", ode, 0, h, {"abstol": 1e-11, "reltol": 1e-11})
    xr = xc = np.concatenate([traj.q[0], traj.qd[0]])
    R, C = [xr], [xc]
    for k in range(N):
        xr = np.array(radau(x0=xr, p=traj.tau[k])["xf"]).ravel()
        xc = np.array(cvodes(x0=xc, p=traj.tau[k])["xf"]).ravel()
        R.append(xr)
        C.append(xc)
    tip = {w: tip_deformation(model, np.array(Y)[:, :n].T)
           for w, Y in (("radau", R), ("cvodes", C))}
    nlp = tip_deformation(model, traj.q.T)
    peak = np.max(np.abs(tip["cvodes"]["u"]))
    assert np.max(np.abs(nlp["u"] - tip["radau"]["u"])) <= 1e-5 * peak
    assert np.max(np.abs(traj.q[:, :model.ntau] - np.array(R)[:, :model.ntau])) <= 1e-6
    check = verify(model, traj)
    grid = np.max(np.abs(nlp["u"] - tip["cvodes"]["u"])) / peak
    # verify's peak is over every output sample (the nodes among them), so its relative
    # difference is at most the nodes' one, and the peak between nodes is not twice theirs
    assert 0.5 * grid <= check.agreement["tip_relative"]["u"] <= grid * (1 + 1e-9)
    assert grid > 100 * np.max(np.abs(nlp["u"] - tip["radau"]["u"])) / peak


def test_a_grid_too_coarse_for_the_rest_band_still_gives_a_manoeuvre():
    """The paper's PTP on the one-mode arm in 1 s is solvable (N = 12 converges at the first
    attempt, its modes within the rest band at T), but on N = 6 intervals of 167 ms (the
    9-Hz bending mode at the target has omega h = 9.4, so Radau's collocation keeps a third
    of its amplitude per interval, and theta1 runs at its 3 rad/s bound) the banded problem
    is infeasible: the ladder prices the modes' rest instead and that converges. The answer
    is that manoeuvre, less accurate and saying so: its joints reach the target exactly (the
    joints' rest stays a constraint, linear in the NLP's variables, so IPOPT's Newton steps
    meet it to rounding: 1e-9 with margin) and the CVODES replay's joints agree within
    verify's 1e-3; its modes do not end at rest (the N = 12 solution's modes end within 1e-2
    of the static sag, as in test_rest_to_rest_ends_in_the_static_equilibrium; the N = 6
    one leaves over 100x more energy in them at T, measured 940x), the metadata names the
    modal state farthest from rest, the message says so and to raise N, and verify does
    not call it ok."""
    from flexarm.optimize.problem import REST_BAND

    model, start, target, T = _bundled("spherical_rrp")
    q_eq = model.static_equilibrium(np.concatenate([target, np.zeros(model.nq - 3)]))
    sag = np.max(np.abs(q_eq[3:]))
    fine = optimize_ptp(model, start, target, T=T, N=12)
    assert fine.status == "ok" and len(fine.attempts) == 1, fine.message
    assert np.max(np.abs(fine.q[-1, 3:] - q_eq[3:])) <= 10 * REST_BAND * sag
    traj = optimize_ptp(model, start, target, T=T, N=6)
    assert traj.status == "ok", traj.message
    rest = traj.metadata["rest_at_T"]
    assert rest["priced"] and not rest["within_band"] and rest["band_multiple"] > 1
    modal = list(model.coordinates[3:])
    assert rest["worst"] in modal + [f"rate of {c}" for c in modal]
    assert f"{rest['worst']} ends {rest['band_multiple']:.3g} times the band" in traj.message
    priced = [a for a in traj.attempts if a["what"].startswith("the modes' rest")]
    assert len(priced) == 1 and priced[0]["return_status"] == "Solve_Succeeded"
    assert traj.attempts[-1]["what"] == "the rest band again from the priced solution"
    assert traj.attempts[-1]["return_status"] != "Solve_Succeeded"
    assert "cannot bring them within the rest band" in traj.message and "larger N" in traj.message
    np.testing.assert_allclose(traj.q[-1, :3], q_eq[:3], atol=1e-9)
    np.testing.assert_allclose(traj.qd[-1, :3], 0.0, atol=1e-9)
    energy = {}  # left at T about the static equilibrium (M, K there: numpy, not the NLP's)
    M, K = (np.array(f(q_eq)) for f in (model.dynamics.mass_matrix, model.dynamics.stiffness))
    for name, t in (("fine", fine), ("coarse", traj)):
        dq = t.q[-1] - q_eq
        energy[name] = 0.5 * t.qd[-1] @ M @ t.qd[-1] + 0.5 * dq[3:] @ K[3:, 3:] @ dq[3:]
    assert energy["coarse"] > 100 * energy["fine"]  # measured 1.7e-6 J against 1.8e-9 J
    check = verify(model, traj)
    assert check.status == "failed" and traj.message in check.message
    assert check.replay.status == "ok" and check.agreement["joints"] <= 1e-3, check.message


@pytest.mark.slow
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow)
                                  if n == "ur5_flexible" else n for n in sorted(FEW_MODES)])
def test_a_bundled_manoeuvre_converges_on_the_default_grid(name):
    """(ur5_flexible is slow: six joints, its per-point derivatives compile in the
    background for minutes while it solves on the VM.)"""
    _converges_and_agrees(*_bundled(name), N=100, coarse=name in UNRESOLVED_AT_DEFAULT)


#: Payload centres of the paper's arm (m): the centre and the corners of a 0.1 m box in x, y.
OFFSETS = ([0.0, 0.0, 0.0], [-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [-0.05, 0.05, 0.0],
           [0.05, 0.05, 0.0])


@pytest.mark.slow
@pytest.mark.parametrize("offset", OFFSETS, ids=lambda o: f"{o[0]:+.2f},{o[1]:+.2f}")
def test_five_payload_offsets_of_the_paper_arm_converge_from_the_default_guess(offset):
    """The paper's arm (every mode of its model file) on its controller file's manoeuvre at
    the default N = 100 and T = 1.5 s, its payload at the centre and the four corners of a
    0.1 m box: each converges from the default guess at the first attempt and its replay
    agrees with the NLP within verify's default tolerance (one test per offset, so that the
    suite's workers share them)."""
    model, _, spec = build_ptp("spherical_rrp", "lqi_paper")
    arm = model.with_overrides({"payload.offset": offset})
    traj = optimize_ptp(arm, spec["start"], spec["target"], T=1.5, N=100)
    assert traj.status == "ok", (offset, traj.message)
    assert len(traj.attempts) == 1, (offset, traj.attempts)
    check = verify(arm, traj)
    assert check.status == "ok", (offset, check.message)


def test_a_failure_says_why_where_and_what_was_tried(written, tmp_path):
    """1e-3 N m per joint cannot turn the arm 60 deg in 1 s (the shoulder carries more than
    0.1 kg m^2, so it accelerates at most 1e-2 rad/s^2 and turns less than 5e-3 rad): the
    problem is infeasible on every grid. The failure must say why (infeasible; IPOPT may
    also end at its iteration limit or numerically while looking for a feasible point), name
    the most violated constraint with a time inside the horizon, and list the attempts,
    which survive the trajectory file."""
    model = load_model(written["twist_last"])
    traj = optimize_ptp(model, *WRITTEN["twist_last"][:2], T=1.0, N=8,
                        limits=Limits(tau=(1e-3, 1e-3)), objective=Objective(vibration=0.0))
    assert traj.status == "not_converged"
    failure = traj.metadata["failure"]
    assert failure["reason"] in ("infeasible", "iteration_limit", "numerical")
    assert failure["constraint"] and failure["violation"] > 0
    assert failure["time"] is None or 0.0 <= failure["time"] <= 1.0
    assert failure["constraint"] in traj.message and "tried:" in traj.message
    assert "column" not in traj.message  # the row and the time in plain words
    if failure["time"] is not None:
        assert f"t = {failure['time']:.4g} s" in traj.message
    assert len(traj.attempts) >= 2 and traj.attempts[0]["what"] == "as asked"
    assert {a["N"] for a in traj.attempts} >= {8}
    path = traj.save(tmp_path / "failed.npz")
    again = Trajectory.load(path)
    assert again.attempts == json.loads(json.dumps(traj.attempts))


def test_an_iteration_limit_is_named_as_such(written):
    """Two iterations without the ladder: the reason is the iteration limit, not
    infeasibility, and only one attempt is recorded."""
    model = load_model(written["flex_first"])
    traj = optimize_ptp(model, *WRITTEN["flex_first"], N=8, ipopt_options={"ipopt.max_iter": 2},
                        ladder=False)
    assert traj.status == "not_converged"
    assert traj.metadata["failure"]["reason"] == "iteration_limit"
    assert traj.message.startswith("iteration_limit")
    assert len(traj.attempts) == 1 and traj.attempts[0]["iterations"] == 2


def test_run_optimal_ptp_and_verify_take_a_ptp_problem():
    """The problem declared once is what run_optimal_ptp solves and verify judges: its
    summary records the problem's own limits and horizon, and verify(problem, traj) is
    verify(model, traj) (the same replay, so the same agreement to the last digit)."""
    from flexarm import PTPProblem
    from flexarm.runtime.resources import controller_for
    from flexarm.studies.optimal_ptp import run_optimal_ptp

    model, start, target, T = _bundled("planar_rp")
    problem = PTPProblem(model, start, target, T)
    result = run_optimal_ptp(problem, controller=controller_for("planar_rp"), N=20)
    assert result.trajectory.status == "ok", result.trajectory.message
    from dataclasses import asdict

    assert result.summary["limits"] == asdict(problem.limits) and result.summary["T"] == T
    assert result.summary["start"] == list(problem.start[0])
    a, b = verify(problem, result.trajectory), verify(model, result.trajectory)
    assert a.agreement == b.agreement


@pytest.mark.parametrize("method", ["collocation", "shooting", "closed_loop"])
def test_the_ledger_counts_every_constraint_row_as_opti_does(written, method):
    """The ledger counts the rows each constraint adds (its relation's elements) instead of
    asking Opti after each one (which rebuilds the problem every time). Oracle: Opti's own
    row count, and every block contiguous from 0 to it, on the transcriptions that add
    equalities, inequalities and double bounds (collocation, multiple shooting, a loop
    inside the NLP)."""
    from flexarm import Collocation, MultipleShooting, PTPProblem, lqi

    model = load_model(written["twist_last"])
    start, target, T = WRITTEN["twist_last"]
    feedback = None
    if method == "closed_loop":
        feedback = [lqi(model, target, [1.0, 1.0, 0.0, 0.0, 10.0, 10.0], [1e-3] * 2)]
    problem = PTPProblem([model], start, target, T, feedback=feedback)
    transcription = MultipleShooting(6) if method == "shooting" else Collocation(6)
    nlp = problem.build(transcription)
    blocks = nlp.ledger.blocks
    assert blocks[0].start == 0 and blocks[-1].stop == nlp.opti.ng == nlp.ledger.rows
    assert all(a.stop == b.start for a, b in zip(blocks, blocks[1:]))
