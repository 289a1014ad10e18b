"""`shoreline bench`'s run-level figures: the protocol floor (a real multi-process run of the message
pattern), the design's message count, the scaling figure, and its flags' errors."""
from __future__ import annotations

import pytest

from deploy.bench import bench
from deploy.bench.floor import measure


@pytest.mark.system
def test_floor_runs_the_lockstep_message_pattern_over_real_processes():
    d = measure(3, ticks=60, warmup=10)
    assert d["n"] == 3 and d["ticks"] == 60 and d["messages_per_tick"] == 9
    assert d["ticks_per_s"] > 0 and d["wall_us_per_tick"] == pytest.approx(1e6 / d["ticks_per_s"], rel=0.01)
    assert d["cpu_us_per_tick"]["world"] > 0 and d["cpu_us_per_tick"]["agents"] > 0


def test_messages_per_tick_counts_one_sensor_message_per_robot():
    paper = bench.messages_per_tick(bench._scenario("paper"))
    # 3 scans carrying their speeds + the clock every 5th tick to 3 agents and the launcher; 3 × 2 peer
    # deliveries + 3 commands + telemetry every 5th tick
    assert paper == {"world": 3.8, "agents": 9.6, "total": 13.4, "peer": 6.0, "topology": "all", "relayed_per_message": 0}
    ring = bench.messages_per_tick(bench._scenario("ring10", ["link.topology=ring:2"]))
    assert ring["peer"] == 40.0 and ring["relayed_per_message"] == 4      # N·2K, not N(N − 1) = 90


def test_scaling_figure_is_drawn(tmp_path):
    out = bench.plot_scaling({"wall_ms_per_tick_by_n": {"3": 8.7, "6": 23.8, "10": 59.4, "20": 212.7}},
                             tmp_path / "scaling.png")
    assert out.stat().st_size > 10_000


def test_short_runs_keep_a_plan_that_needs_longer():
    assert bench._short("paper", 4.0) == []                  # its last segment starts at 26 s
    assert bench._short("ring10", 8.0) == ["run.duration_s=8.0"]   # its second segment starts at 6 s


def test_plot_without_lockstep_is_a_one_line_error(capsys):
    with pytest.raises(SystemExit) as e:
        bench.main(["--no-stages", "--plot", "x.png"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("--plot: needs --lockstep SIM_S (the runs it draws)")


@pytest.mark.system
def test_per_robot_cpu_measures_both_cases_side_by_side():
    """The per-robot figure (``--per-robot``): both engines stepped in alternating blocks, a positive
    agent CPU per robot-tick each (the firmwares' share of the process's), and the ratio of the two."""
    d = bench.per_robot_cpu(2, cases=("paper", "square4"))
    for name, n in (("paper", 3), ("square4", 4)):
        r = d[name]
        assert r["n"] == n and r["blocks"] == 2
        assert 0 < r["agent_us_per_robot_tick"] <= r["process_cpu_us_per_robot_tick"]
    assert d["ratio_agent"] == pytest.approx(d["square4"]["agent_us_per_robot_tick"]
                                             / d["paper"]["agent_us_per_robot_tick"], abs=0.01)
