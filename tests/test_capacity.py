"""The scaling model (deploy.capacity): its costs from a benchmark row, its terms, and a host's
capacity."""

import pytest

from deploy import capacity


def row(**over) -> dict:
    """A swarm_bench row of 100 agents over 50 steps, with round figures."""
    base = {
        "shape": "1",
        "method": "dc",
        "agents": 100,
        "agent_steps": 5000,
        "agent_pss_mb": 16.0,
        # whole-life figures, start-up included: the model must not read them
        "cpu_s": {"agents": 99.0, "launcher": 99.0, "world": 99.0, "pheromone_server": 99.0, "virtual_agent": 99.0},
        "cpu_s_stepping": {
            "agents": 10.0,
            "launcher": 2.0,
            "world": 0.5,
            "pheromone_server": 0.25,
            "virtual_agent": 0.5,
        },
        "by_key_class": {
            "tick": {"messages": 0.0, "bytes": 0.0, "received_messages": 1.0, "received_bytes": 200.0},
            "sense": {"messages": 0.0, "bytes": 0.0, "received_messages": 1.0, "received_bytes": 300.0},
            "coord": {"messages": 1.0, "bytes": 32.0, "received_messages": 4.0, "received_bytes": 128.0},
            "intent": {"messages": 1.0, "bytes": 40.0, "received_messages": 0.0, "received_bytes": 0.0},
            "weights": {"messages": 0.0, "bytes": 0.0, "received_messages": 0.02, "received_bytes": 9000.0},
        },
    }
    return base | over


def test_costs_are_per_agent_step_from_step_0_and_leave_joining_out():
    c = capacity.Costs.measured(row(), latency_s=0.004)
    assert c.parallel_s == pytest.approx((10.0 + 2.0 + 0.5) / 5000)  # agents, launcher and router, virtual agent
    assert c.serial_s == pytest.approx((0.5 + 0.25) / 5000)  # world, pheromone server
    # in: its priority and intent, its tick and window; out: its tick, window and 4 priorities
    assert c.router_msgs == pytest.approx(2 + 2 + 6)
    assert c.router_bytes == pytest.approx(72 + 500 + 628)
    assert c.remote_bytes == pytest.approx(500)
    assert (c.latency_s, c.pss_mb) == (0.004, 16.0)


def test_a_run_without_agent_steps_is_refused():
    for bad in (row(agent_steps=0), row(cpu_s_stepping=None)):  # (None: it ended before step 0)
        with pytest.raises(ValueError, match="1 dc: a run without agent-steps"):
            capacity.Costs.measured(bad, 0.004)


def test_projection_terms():
    c = capacity.Costs.measured(row(), latency_s=0.004)
    one = capacity.project(c, 100, 1, 2)
    assert one.hosts_cpu_s == pytest.approx(100 * 0.0025 / 2)
    assert one.serial_s == pytest.approx(100 * 0.00015)
    assert one.latency_s == capacity.project(c, 100, 1, 2, hop_s=0.001).latency_s == 0.004  # no hop on one host
    assert one.step_s == pytest.approx(0.125 + 0.015 + 0.004)
    assert one.steps_per_s == pytest.approx(1 / 0.144)
    assert one.world_host_egress_bytes == 0  # every agent beside the world
    assert one.binds == "the hosts' CPU"
    many = capacity.project(c, 100_000, 800, 2, hop_s=0.001)
    assert many.hosts_cpu_s == pytest.approx(one.hosts_cpu_s * 1.25)  # 125 agents a host, not 100
    assert many.latency_s == pytest.approx(0.006)  # two router-to-router hops
    assert many.router_msgs_per_step == pytest.approx(125 * 10)
    assert many.world_host_egress_bytes == pytest.approx(100_000 * 799 / 800 * 500)
    assert many.binds == "the world and the pheromone server (serial)"


def test_bad_sizes_are_refused():
    c = capacity.Costs.measured(row(), 0.004)
    with pytest.raises(ValueError, match="at least 1, not 10, 0, 2"):
        capacity.project(c, 10, 0, 2)


def test_host_capacity_by_memory_and_by_cpu():
    c = capacity.Costs.measured(row(), 0.004)
    assert capacity.host_capacity(c, cores=2, memory_mb=24_000, steps_per_s=1.0) == (1500, 800)
    assert capacity.host_capacity(c, cores=2, memory_mb=24_000, steps_per_s=4.0) == (1500, 200)
