"""Firmware cores: the task scheduler, the supervisor state machine and predict_state.

Pure cores, driven with hand-picked integer times (µs); no sleeps, no wall-clock waits. Run with ``-s``
to see the measured errors of predict_state against its exact oracle.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from agent.formation import formation_state, predict_state, state_from_frame, tangent_axes
from agent.supervisor import ACTIVE, BOOT, FAILSAFE, STOPPED, WAIT, WARMUP, Inputs, Supervisor
from agent.tasks import Scheduler, TaskSpec, task_table

# ============================================================================ scheduler

BASE_US = 20_000                      # a 50 Hz time base
SPECS = (TaskSpec("fast", 50.0, 1_000_000), TaskSpec("mid", 25.0, 1_000_000), TaskSpec("slow", 10.0, 1_000_000))


def _recording_scheduler(specs=SPECS, start_us: int = 0):
    log: list[tuple[str, int]] = []
    fns = {s.name: (lambda now, name=s.name: log.append((name, now))) for s in specs}
    return Scheduler(specs, fns, start_us), log


def test_task_periods_are_integer_microseconds():
    assert [s.period_us for s in SPECS] == [20_000, 40_000, 100_000]
    table = task_table(50.0, 50.0, 25.0, 50.0, 10.0)
    assert [s.name for s in table] == ["sensor", "peer", "estimator", "control", "telemetry"]


def test_rates_on_50hz_time_base_run_right_counts_in_table_order():
    sch, log = _recording_scheduler()
    for k in range(50):                                    # one second: t = 0 … 980 ms
        ran = sch.run_due(k * BASE_US)
        # within one instant, tasks run in table order
        assert ran == [s.name for s in SPECS if s.name in ran]
    counts = {n: sum(1 for m, _ in log if m == n) for n in ("fast", "mid", "slow")}
    assert counts == {"fast": 50, "mid": 25, "slow": 10}
    # by hand: 'mid' every 2nd tick, 'slow' every 5th
    assert [t for n, t in log if n == "mid"] == [k * 40_000 for k in range(25)]
    assert [t for n, t in log if n == "slow"] == [k * 100_000 for k in range(10)]
    assert log[:4] == [("fast", 0), ("mid", 0), ("slow", 0), ("fast", 20_000)]
    st = sch.stats()
    assert all(st[n]["skipped"] == 0 and st[n]["overruns"] == 0 for n in st)
    assert st["fast"]["runs"] == 50


def test_time_jump_of_three_and_a_half_periods_runs_once_and_counts_three_skipped():
    spec = (TaskSpec("fast", 50.0, 1_000_000),)
    sch, log = _recording_scheduler(spec)
    sch.run_due(0)                                         # next due 20 ms
    jump_us = 20_000 + 35_000 * 2                          # due time + 3.5 periods = 90 ms
    assert sch.run_due(jump_us) == ["fast"]
    # never bursts: the same instant again runs nothing
    assert sch.run_due(jump_us) == []
    st = sch.stats()["fast"]
    assert st["runs"] == 2 and st["skipped"] == 3          # 40, 60, 80 ms missed; 20 ms served late
    # next due on the original grid, the first boundary after now
    assert sch.next_due_us() == 100_000
    assert sch.run_due(99_999) == []
    assert sch.run_due(100_000) == ["fast"]
    assert sch.stats()["fast"]["skipped"] == 3
    assert [t for _, t in log] == [0, 90_000, 100_000]


def test_late_by_less_than_one_period_skips_nothing():
    spec = (TaskSpec("fast", 50.0, 1_000_000),)
    sch, _ = _recording_scheduler(spec)
    sch.run_due(0)
    sch.run_due(39_999)                                    # due at 20 ms, 0.99 period late
    assert sch.stats()["fast"]["skipped"] == 0
    assert sch.next_due_us() == 40_000


def test_next_due_is_earliest_task_and_honours_start_time():
    sch, _ = _recording_scheduler(start_us=5_000)
    assert sch.next_due_us() == 5_000
    assert sch.run_due(4_999) == []                        # nothing before the start
    assert sch.run_due(5_000) == ["fast", "mid", "slow"]
    assert sch.next_due_us() == 25_000
    sch.run_due(25_000)                                    # only 'fast'
    assert sch.next_due_us() == 45_000                     # 'fast' and 'mid' both due at 45 ms
    assert sch.run_due(45_000) == ["fast", "mid"]
    assert sch.next_due_us() == 65_000


def _busy_work(min_ns: int) -> int:
    """A little CPU work that lasts at least min_ns on the monotonic performance counter (no sleep)."""
    t0 = time.perf_counter_ns()
    acc = 0
    while time.perf_counter_ns() - t0 < min_ns:
        acc += 1
    return acc


def test_overrun_counted_when_run_exceeds_zero_budget():
    specs = (TaskSpec("busy", 50.0, 0), TaskSpec("idle", 50.0, 1_000_000))
    sch = Scheduler(specs, {"busy": lambda now: _busy_work(5_000), "idle": lambda now: None})
    for k in range(3):
        sch.run_due(k * BASE_US)
    st = sch.stats()
    assert st["busy"]["runs"] == 3 and st["busy"]["overruns"] == 3
    assert st["busy"]["max_us"] >= 5 and st["busy"]["mean_us"] >= 5
    assert st["idle"]["runs"] == 3 and st["idle"]["overruns"] == 0


def test_missing_task_function_raises_value_error_naming_it():
    with pytest.raises(ValueError, match="slow"):
        Scheduler(SPECS, {"fast": lambda now: None, "mid": lambda now: None})


# ============================================================================ supervisor

T0 = 1_000_000


def _inp(now, *, world=True, peers=True, ticking=True, stop=False, scan=0, speed=0, est=0):
    """Inputs at now_us; scan/speed/est are ages (µs) of the newest sample, None = never received."""
    age = lambda a: None if a is None else now - a     # noqa: E731
    return Inputs(now_us=now, world_alive=world, peers_alive=peers, ticking=ticking, stop=stop,
                  last_scan_us=age(scan), last_speed_us=age(speed), last_estimate_ok_us=age(est))


def _active_supervisor() -> Supervisor:
    sup = Supervisor(200_000, 200_000, 200_000)
    sup.step(_inp(T0))                                     # boot → wait → warmup
    sup.step(_inp(T0 + 20_000))                            # fresh estimate → active
    assert sup.mode == ACTIVE
    sup.events.clear()
    return sup


def test_boot_wait_warmup_active_sequence():
    sup = Supervisor(200_000, 200_000, 200_000)
    assert sup.mode == BOOT and not sup.may_actuate
    assert sup.step(_inp(T0, world=False, scan=None, speed=None, est=None)) == WAIT
    assert sup.step(_inp(T0 + 1, peers=False, scan=None, speed=None, est=None)) == WAIT
    assert sup.step(_inp(T0 + 2, ticking=False, scan=None, speed=None, est=None)) == WAIT
    assert sup.step(_inp(T0 + 3, est=None)) == WARMUP
    assert sup.step(_inp(T0 + 4, est=1)) == WARMUP         # an older estimate does not activate
    assert sup.step(_inp(T0 + 5, est=0)) == ACTIVE
    assert [(e[1], e[2], e[3]) for e in sup.events] == [
        (BOOT, WAIT, "booted"), (WAIT, WARMUP, "world and peers alive"), (WARMUP, ACTIVE, "estimate ready")]
    assert [e[0] for e in sup.events] == [T0, T0 + 3, T0 + 5]


@pytest.mark.parametrize("which, reason", [("scan", "scan stale"), ("speed", "speed stale"),
                                           ("est", "estimate invalid")])
def test_active_to_failsafe_on_each_stale_input(which, reason):
    sup = _active_supervisor()
    now = T0 + 40_000
    # exactly at the timeout is still fresh (age > timeout is stale)
    assert sup.step(_inp(now, **{which: 200_000})) == ACTIVE
    assert sup.step(_inp(now + 1, **{which: 200_001})) == FAILSAFE
    assert not sup.may_actuate
    assert sup.events == [(now + 1, ACTIVE, FAILSAFE, reason)]


def test_never_received_input_counts_as_stale():
    sup = _active_supervisor()
    assert sup.step(_inp(T0 + 40_000, speed=None)) == FAILSAFE
    assert sup.events[-1][3] == "speed stale"


def test_failsafe_recovers_to_active_only_with_fresh_estimate_and_fresh_inputs():
    sup = _active_supervisor()
    now = T0 + 40_000
    sup.step(_inp(now, scan=300_000))
    assert sup.mode == FAILSAFE
    assert sup.step(_inp(now + 1, scan=300_000, est=0)) == FAILSAFE   # estimate ok but scan still stale
    assert sup.step(_inp(now + 2, est=5)) == FAILSAFE                 # inputs fresh, estimate not new
    assert sup.step(_inp(now + 3)) == ACTIVE
    assert sup.may_actuate
    assert sup.events[-1] == (now + 3, FAILSAFE, ACTIVE, "inputs recovered")


@pytest.mark.parametrize("setup", ["boot", "wait", "warmup", "active", "failsafe"])
def test_stop_command_stops_from_any_mode_and_is_final(setup):
    sup = Supervisor(200_000, 200_000, 200_000)
    if setup != "boot":
        sup.step(_inp(T0, world=setup != "wait"))
    if setup in ("active", "failsafe"):
        sup.step(_inp(T0 + 1))
    if setup == "failsafe":
        sup.step(_inp(T0 + 2, scan=None))
    assert sup.mode == setup
    assert sup.step(_inp(T0 + 10, stop=True)) == STOPPED
    assert sup.events[-1][2:] == (STOPPED, "stop command")
    assert sup.step(_inp(T0 + 20)) == STOPPED                # all inputs fine: stays stopped
    assert not sup.may_actuate


@pytest.mark.parametrize("setup", ["warmup", "active", "failsafe"])
def test_world_gone_stops_after_wait(setup):
    sup = Supervisor(200_000, 200_000, 200_000)
    sup.step(_inp(T0))
    if setup in ("active", "failsafe"):
        sup.step(_inp(T0 + 1))
    if setup == "failsafe":
        sup.step(_inp(T0 + 2, est=None))
    assert sup.mode == setup
    assert sup.step(_inp(T0 + 10, world=False)) == STOPPED
    assert sup.events[-1][2:] == (STOPPED, "world gone")
    assert sup.step(_inp(T0 + 20)) == STOPPED


def test_world_not_yet_alive_in_wait_is_not_world_gone():
    sup = Supervisor(200_000, 200_000, 200_000)
    for k in range(3):
        assert sup.step(_inp(T0 + k, world=False)) == WAIT


def test_may_actuate_only_in_active():
    sup = Supervisor(200_000, 200_000, 200_000)
    seen = {}
    script = [_inp(T0, world=False), _inp(T0 + 1, est=None), _inp(T0 + 2), _inp(T0 + 3, scan=None),
              _inp(T0 + 4), _inp(T0 + 5, stop=True)]
    for i in script:
        sup.step(i)
        seen[sup.mode] = sup.may_actuate
    assert seen == {WAIT: False, WARMUP: False, ACTIVE: True, FAILSAFE: False, STOPPED: False}


# ============================================================================ predict_state

def _circle_oracle(centre, radius, r_lab, v_lab, direction, inside=False):
    """Exact tangent-frame state of a formation near a circle: the closest point of a circle to the
    COM is on the ray from the centre through the COM; outward normal points from the boundary to the
    COM; curvature w.r.t. it is −1/R outside the disc (convex) and +1/R inside (a round arena)."""
    rc = r_lab.mean(axis=0)
    u = (rc - centre) / np.hypot(*(rc - centre))
    point = centre + radius * u
    normal = -u if inside else u
    axes, kappa = tangent_axes(normal, (1.0 if inside else -1.0) / radius, direction)
    return state_from_frame(r_lab, v_lab, point, axes, kappa), axes


def _line_oracle(p0, theta, r_lab, v_lab, direction):
    """Exact state next to the straight line through p0 along angle theta (κ = 0)."""
    t_hat = np.array([np.cos(theta), np.sin(theta)])
    rc = r_lab.mean(axis=0)
    point = p0 + ((rc - p0) @ t_hat) * t_hat
    normal = (rc - point) / np.hypot(*(rc - point))
    axes, kappa = tangent_axes(normal, 0.0, direction)
    return state_from_frame(r_lab, v_lab, point, axes, kappa), axes


R_LAB = np.array([[-3.1, 0.4], [-3.3, -0.6], [-2.4, 0.1]])
V_LAB = np.array([[0.2, -1.0], [0.4, -1.3], [-0.1, -0.8]])
A_LAB = np.array([[1.5, -0.5], [-2.0, 1.0], [0.3, 2.5]])


def _state_errors(a, b) -> float:
    return max(float(np.abs(a.positions_m - b.positions_m).max()),
               float(np.abs(a.velocities_m_s - b.velocities_m_s).max()),
               abs(a.kappa_1_m - b.kappa_1_m), abs(a.d_c_m - b.d_c_m), abs(a.n_c_m - b.n_c_m),
               abs(a.gamma_c_m_s - b.gamma_c_m_s), abs(a.phi_c_rad - b.phi_c_rad),
               float(np.abs(a.kin.s - b.kin.s).max()), float(np.abs(a.kin.s_dot - b.kin.s_dot).max()),
               abs(a.kin.upsilon - b.kin.upsilon))


def test_predict_state_with_zero_dt_returns_same_state():
    st = formation_state(R_LAB - [-2.0, 0.0], V_LAB, -0.5)
    out, axes = predict_state(st, A_LAB, 0.0)
    assert out is st
    assert np.array_equal(axes, np.eye(2))
    out, axes = predict_state(st, A_LAB, -0.01)             # negative: no prediction backwards
    assert out is st


@pytest.mark.parametrize("direction", [1, -1])
def test_predict_state_far_from_straight_boundary_matches_exact_motion(direction):
    # κ = 0: the boundary is the line itself, so the only approximation is none at all; the
    # predicted state must match the exact one to round-off (1e-12 on O(1) numbers → tol 1e-9).
    p0, theta = np.array([-8.0, 2.0]), 1.2                   # formation ~5 m from the line
    st0, axes0 = _line_oracle(p0, theta, R_LAB, V_LAB, direction)
    assert st0.kappa_1_m == 0.0 and st0.d_c_m > 4.0
    worst = 0.0
    for dt in (0.02, 0.1, 0.5):
        a_o = A_LAB @ axes0                                 # tangent axes of the current state
        got, axes_new = predict_state(st0, a_o, dt)
        r1 = R_LAB + V_LAB * dt + 0.5 * A_LAB * dt * dt
        v1 = V_LAB + A_LAB * dt
        exact, axes1 = _line_oracle(p0, theta, r1, v1, direction)
        err = max(_state_errors(got, exact), float(np.abs(axes_new - axes0.T @ axes1).max()))
        worst = max(worst, err)
        assert err < 1e-9, (dt, err)
    print(f"\n[predict_state, line, direction {direction:+d}] worst error {worst:.1e}")


@pytest.mark.parametrize("direction, inside", [(1, False), (-1, False), (1, True)])
def test_predict_state_near_circle_matches_exact_closest_point(direction, inside):
    # κ ≠ 0 on a circle: the osculating circle IS the boundary, so predict_state is exact here too,
    # however far the tangent frame turns (0.11–0.14 rad at dt = 1 s here, printed). Tolerance:
    # round-off, 1e-9.
    radius = 2.0
    if inside:                                              # inside a round arena of radius 6
        radius, centre = 6.0, np.array([-0.5, 2.0])
    else:
        centre = np.array([-2.8 + 4.7, -0.0])              # COM ~2.7 m outside a disc of radius 2
    st0, axes0 = _circle_oracle(centre, radius, R_LAB, V_LAB, direction, inside)
    assert st0.kappa_1_m == pytest.approx(-direction * (1.0 if inside else -1.0) / radius)
    worst = 0.0
    for dt in (0.02, 0.1, 0.3, 1.0):
        got, axes_new = predict_state(st0, A_LAB @ axes0, dt)
        r1 = R_LAB + V_LAB * dt + 0.5 * A_LAB * dt * dt
        v1 = V_LAB + A_LAB * dt
        exact, axes1 = _circle_oracle(centre, radius, r1, v1, direction, inside)
        turn = abs(np.arctan2(axes1[1, 0], axes1[0, 0]) - np.arctan2(axes0[1, 0], axes0[0, 0]))
        err = max(_state_errors(got, exact), float(np.abs(axes_new - axes0.T @ axes1).max()))
        worst = max(worst, err)
        assert err < 1e-9, (dt, err, turn)
    print(f"\n[predict_state, circle R={radius} inside={inside} direction {direction:+d}] worst error "
          f"{worst:.1e} (frame turn at the longest dt {turn:.2f} rad)")


def test_warmup_does_not_activate_with_stale_speed():
    sup = Supervisor(200_000, 200_000, 200_000)
    sup.step(_inp(T0))
    assert sup.mode == WARMUP
    sup.step(_inp(T0 + 20_000, speed=500_000, est=0))      # speed 0.5 s old, estimate fresh
    assert sup.mode != ACTIVE and not sup.may_actuate
