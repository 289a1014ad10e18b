"""Link model: deterministic fates, loss within binomial bounds, delays in range, lockstep order."""

import math

import pytest

from protocol.link import LinkModel, LinkReceiver


def test_same_seed_gives_same_fates_and_other_seed_differs():
    a = LinkModel(0.01, 0.02, 0.3, seed=7)
    b = LinkModel(0.01, 0.02, 0.3, seed=7)
    c = LinkModel(0.01, 0.02, 0.3, seed=8)
    fa = [a.fate(s, d, q) for s in range(3) for d in range(3) for q in range(50)]
    assert fa == [b.fate(s, d, q) for s in range(3) for d in range(3) for q in range(50)]
    assert fa != [c.fate(s, d, q) for s in range(3) for d in range(3) for q in range(50)]


def test_fate_is_a_pure_function_independent_of_call_order():
    m = LinkModel(0.0, 0.05, 0.2, seed=1)
    forward = [m.fate(0, 1, q) for q in range(100)]
    backward = [m.fate(0, 1, q) for q in reversed(range(100))][::-1]
    assert forward == backward


def test_links_in_each_direction_have_independent_fates():
    m = LinkModel(0.0, 0.05, 0.5, seed=3)
    assert [m.fate(0, 1, q) for q in range(64)] != [m.fate(1, 0, q) for q in range(64)]
    assert [m.fate(0, 1, q) for q in range(64)] != [m.fate(0, 2, q) for q in range(64)]


@pytest.mark.parametrize("loss", [0.0, 0.05, 0.3])
def test_loss_rate_is_within_binomial_bounds_over_10000_messages(loss):
    m = LinkModel(0.0, 0.0, loss, seed=11)
    n = 10_000
    lost = sum(m.fate(q % 3, (q + 1) % 3, q)[0] for q in range(n))
    sigma = math.sqrt(n * loss * (1 - loss))
    assert abs(lost - n * loss) <= 4.5 * sigma  # loss = 0: exactly none lost


def test_delays_are_in_delay_plus_jitter_range_and_spread():
    m = LinkModel(0.03, 0.02, 0.0, seed=5)
    delays = [m.fate(0, 1, q)[1] for q in range(5000)]
    assert all(0.03 <= d < 0.05 for d in delays)
    assert min(delays) < 0.031 and max(delays) > 0.049
    assert abs(sum(delays) / len(delays) - 0.04) < 0.001


def test_zero_link_has_no_loss_and_no_delay():
    m = LinkModel()
    assert m.is_ideal and all(m.fate(0, 1, q) == (False, 0.0) for q in range(100))


@pytest.mark.parametrize("kw, field", [({"delay_s": -0.1}, "delay_s"), ({"jitter_s": math.inf}, "jitter_s"),
                                       ({"loss": 1.0}, "loss"), ({"loss": -0.1}, "loss"), ({"seed": 2**64}, "seed")])
def test_invalid_model_parameters_raise_naming_them(kw, field):
    with pytest.raises(ValueError, match=field):
        LinkModel(**kw)


def test_lockstep_zero_delay_message_is_usable_in_its_own_tick_and_a_delayed_one_later():
    r = LinkReceiver(LinkModel(), dst=0, clock="lockstep", tick_hz=50.0)
    r.offer(src=1, seq=0, sent=10, payload="a")
    assert r.pop_due(9) == []
    assert r.pop_due(10) == [(1, 0, "a")]
    d = LinkReceiver(LinkModel(delay_s=0.05), dst=0, clock="lockstep", tick_hz=50.0)
    assert d.min_delay_ticks() == 3
    d.offer(src=1, seq=0, sent=10, payload="b")
    assert d.pop_due(12) == [] and d.pop_due(13) == [(1, 0, "b")]


def test_lockstep_delay_rounds_up_to_whole_ticks():
    r = LinkReceiver(LinkModel(delay_s=0.04), dst=0, tick_hz=50.0)  # exactly 2 ticks (float noise tolerated)
    assert r.due_time(5, 0.04) == 7
    assert r.due_time(5, 0.041) == 8
    assert r.due_time(5, 0.0) == 5


def test_lockstep_delivery_order_is_by_due_tick_then_src_then_seq():
    m = LinkModel(delay_s=0.0, jitter_s=0.1, loss=0.0, seed=2)  # up to 5 ticks of jitter at 50 Hz
    r = LinkReceiver(m, dst=0, tick_hz=50.0)
    sent = {}
    for seq in range(20):
        for src in (3, 1, 2):  # offered in a scrambled src order
            r.offer(src, seq, sent=seq, payload=(src, seq))
            sent[(src, seq)] = seq + math.ceil(m.fate(src, 0, seq)[1] * 50 - 1e-9)
    got = []
    for now in range(40):
        batch = r.pop_due(now)
        assert all(sent[(src, seq)] <= now for src, seq, _ in batch)
        got += [(sent[(src, seq)], src, seq) for src, seq, _ in batch]
    assert got == sorted(got) and len(got) == 60
    assert r.counters == {"offered": 60, "lost": 0, "delivered": 60, "overflow": 0}
    assert len(r) == 0 and r.next_due() is None


def test_two_receivers_with_the_same_seed_deliver_identically():
    def run():
        r = LinkReceiver(LinkModel(0.02, 0.05, 0.2, seed=9), dst=2, tick_hz=50.0)
        out = []
        for t in range(50):
            for src in (0, 1):
                r.offer(src, t, t, f"{src}:{t}")
            out.append(r.pop_due(t))
        return out, dict(r.counters)
    assert run() == run()


def test_lost_messages_are_dropped_and_counted():
    r = LinkReceiver(LinkModel(loss=0.5, seed=4), dst=0)
    accepted = [r.offer(1, q, 0, q) for q in range(1000)]
    assert r.counters["lost"] == accepted.count(False) and 400 < r.counters["lost"] < 600
    assert len(r.pop_due(1)) == accepted.count(True)


def test_full_queue_drops_oldest_offered_and_counts_overflow():
    r = LinkReceiver(LinkModel(delay_s=1.0), dst=0, tick_hz=50.0, capacity=3)
    for q in range(5):
        r.offer(1, q, sent=q, payload=q)
    assert r.counters["overflow"] == 2 and len(r) == 3
    assert [p for _, _, p in r.pop_due(10_000)] == [2, 3, 4]


def test_realtime_due_time_is_receive_time_plus_delay_in_us():
    r = LinkReceiver(LinkModel(delay_s=0.005), dst=0, clock="realtime")
    r.offer(1, 0, sent=1_000_000, payload="x")
    assert r.next_due() == 1_005_000
    assert r.pop_due(1_004_999) == []
    assert r.pop_due(1_005_000) == [(1, 0, "x")]


def test_realtime_zero_delay_is_due_at_once():
    r = LinkReceiver(LinkModel(), dst=0, clock="realtime")
    r.offer(1, 0, sent=500, payload="x")
    assert r.pop_due(500) == [(1, 0, "x")]


@pytest.mark.parametrize("kw, field", [({"clock": "sim"}, "clock"), ({"tick_hz": 0}, "tick_hz"), ({"capacity": 0}, "capacity")])
def test_invalid_receiver_parameters_raise_naming_them(kw, field):
    with pytest.raises(ValueError, match=field):
        LinkReceiver(LinkModel(), dst=0, **kw)


# -- topology: who hears whom directly, who relays whom (ring:K) ---------------------------------------

def _reach(n: int, topology: str, origin: int) -> dict[int, int]:
    """Relays each robot needs to hear ``origin``'s message, by flooding the design: a robot hears a
    message when a neighbour of it sent it (the origin) or relays it (and has it)."""
    from protocol.link import neighbours, relayed_origins
    got = {origin: 0}
    hop = 0
    while len(got) < n:
        senders = [f for f in got if f == origin or origin in relayed_origins(f, n, topology)]
        new = {i for i in range(n) if i not in got and any(f in neighbours(i, n, topology) for f in senders)}
        assert new, f"{topology}, N = {n}: robots {sorted(set(range(n)) - set(got))} never hear robot {origin}"
        for i in new:
            got[i] = hop
        hop += 1
    return got


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7, 10, 11, 20])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_ring_topology_reaches_every_robot_within_its_hops_and_bounds_the_relays(n, k):
    from protocol.link import neighbours, relayed_origins
    topo = f"ring:{k}"
    for me in range(n):
        nb = neighbours(me, n, topo)
        assert me not in nb and len(nb) == min(2 * k, n - 1)
        assert len(relayed_origins(me, n, topo)) <= 2 * -(-(n // 2) // k)
    for origin in range(n):
        for robot, relays in _reach(n, topo, origin).items():
            d = min(abs(robot - origin), n - abs(robot - origin))
            assert relays == max(0, -(-d // k) - 1), (origin, robot)     # ⌈d/K⌉ − 1 relays


def test_all_topology_hears_everyone_directly_and_relays_nothing():
    from protocol.link import neighbours, relayed_origins
    assert neighbours(2, 5, "all") == (0, 1, 3, 4) and relayed_origins(2, 5, "all") == ()
    assert neighbours(0, 5, "ring:2") == (1, 2, 3, 4) and relayed_origins(0, 5, "ring:2") == ()   # 2K + 1 ≥ N


@pytest.mark.parametrize("bad", ["ring", "ring:0", "ring:-1", "ring:x", "star:2", "", "ring:2:3"])
def test_a_bad_topology_is_refused_naming_it(bad):
    from protocol.link import ring_k
    with pytest.raises(ValueError, match="ring:K"):
        ring_k(bad)
