"""Attractor choice (eq. 1) against hand computations, and choose() as a sampler of it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learning.handset import DC
from sim.simulator import Simulator
from step import attractor as attr
from step import medium, rng, rules
from step.config import SensingConfig, SirlConfig
from step.grid import window_offsets, windows
from step.shapes import load_shape
from step.view import View

R2 = SensingConfig(radius=2)  # a2 = 1, b2 = 0, c1 = 0.25: D = exp(-2 (dr^2 + dc^2))


def flat(dr: int, dc: int, radius: int = 2) -> int:
    return (dr + radius) * (2 * radius + 1) + dc + radius


def _window(cells: dict[tuple[int, int], float], radius: int = 2) -> np.ndarray:
    side = 2 * radius + 1
    w = np.zeros((side, side), dtype=np.float32)
    for (dr, dc), eps in cells.items():
        w[dr + radius, dc + radius] = eps
    return w


# up 1, right 2, down-right diagonal 3, far corner 5; the own cell (centre) holds nothing
CELLS = {(-1, 0): 1.0, (0, 1): 2.0, (1, 1): 3.0, (-2, -2): 5.0}
WEIGHTS = {(-1, 0): math.exp(-2), (0, 1): 2 * math.exp(-2), (1, 1): 3 * math.exp(-4), (-2, -2): 5 * math.exp(-16)}


def _hand() -> np.ndarray:
    total = sum(WEIGHTS.values())
    p = np.zeros(25)
    for cell, w in WEIGHTS.items():
        p[flat(*cell)] = w / total
    return p


def test_log_kernel_by_hand() -> None:
    k = attr.log_kernel(R2).reshape(5, 5)
    assert k[2, 2] == 0.0
    assert k[1, 2] == pytest.approx(-2) and k[3, 3] == pytest.approx(-4)
    assert k[0, 2] == pytest.approx(-8) and k[0, 0] == pytest.approx(-16)
    cfg = SensingConfig(radius=2, a2=3.0, b2=0.5, c1=0.5)
    k = attr.log_kernel(cfg).reshape(5, 5)
    assert k[1, 2] == pytest.approx(math.log(3.0))  # d = 0.5 = b2
    assert k[2, 2] == pytest.approx(math.log(3.0) - 0.25 / 0.5)  # d = 0
    assert k[3, 1] == pytest.approx(math.log(3.0) - (math.sqrt(2) / 2 - 0.5) ** 2 / 0.5)


def test_probabilities_by_hand() -> None:
    np.testing.assert_allclose(attr.probabilities(_window(CELLS), R2), _hand(), rtol=1e-6, atol=1e-12)
    # a2 cancels; b2 shifts the kernel's peak to d = 0.5 (one cell at radius 2)
    cfg = SensingConfig(radius=2, a2=7.0, b2=0.5, c1=0.5)
    w = {(-1, 0): 1.0 * 1.0, (2, 0): 1.0 * math.exp(-0.5), (1, 1): 2.0 * math.exp(-2 * (math.sqrt(2) / 2 - 0.5) ** 2)}
    p = attr.probabilities(_window({(-1, 0): 1.0, (2, 0): 1.0, (1, 1): 2.0}), cfg)
    total = sum(w.values())
    for cell, weight in w.items():
        assert p[flat(*cell)] == pytest.approx(weight / total, rel=1e-6)
    assert p.sum() == pytest.approx(1.0)


def test_choose_samples_eq1() -> None:
    n = 200_000
    u = rng.uniform(7, np.arange(n), 0, rng.ATTRACTOR)
    window = np.broadcast_to(_window(CELLS), (n, 5, 5))
    pick = attr.choose(window, u, R2)
    counts = np.bincount(pick, minlength=25)
    p = _hand()
    assert counts[p == 0].sum() == 0
    sigma = np.sqrt(n * p * (1 - p))
    assert np.all(np.abs(counts - n * p) <= 5 * sigma + 1), (counts, n * p)


def test_choose_inverse_cdf_edges() -> None:
    """u = 0 and u just below 1 map to the first and last cells of positive weight, never
    to a zero-weight cell (own cell, occupied cell, off-grid cell)."""
    window = np.stack([_window(CELLS)] * 3)
    pick = attr.choose(window, np.array([0.0, 1 - 2**-53, 0.5]), R2)
    assert pick[0] == flat(-2, -2)  # the first positive cell in row-major order
    assert pick[1] == flat(1, 1)  # the last one
    p = _hand()
    assert (p[pick] > 0).all()
    # leading zero rows and cells: row 0 empty, row 1 starts with zeros
    no_corner = {k: v for k, v in CELLS.items() if k != (-2, -2)}
    assert attr.choose(_window(no_corner)[None], np.array([0.0]), R2)[0] == flat(-1, 0)


def test_choose_never_picks_zero_weight_random_windows() -> None:
    gen = np.random.default_rng(3)
    n = 5000
    window = (gen.random((n, 5, 5)) * (gen.random((n, 5, 5)) < 0.15)).astype(np.float32)
    window[:, 2, 2] = 0.0
    window[:2, 0, :] = 0.0  # leading zeros for the two edge draws
    window[:2, 1, 0] = 0.0
    u = np.concatenate([[0.0, 1 - 2**-53], gen.random(n - 2)])
    pick = attr.choose(window, u, R2)
    has = window.reshape(n, -1).max(axis=1) > 0
    assert (pick[~has] == attr.NONE).all()
    assert (window.reshape(n, -1)[has, pick[has]] > 0).all()


def test_choose_batched_equals_one_agent_at_a_time() -> None:
    """The simulator draws for (R, N) windows at once, an agent process for one: same picks."""
    gen = np.random.default_rng(5)
    cfg = SensingConfig(radius=5)
    window = gen.random((4, 300, 11, 11)) * (gen.random((4, 300, 11, 11)) < 0.2)
    u = gen.random((4, 300))
    batched = attr.choose(window, u, cfg)
    one = np.array(
        [[attr.choose(window[r, n][None, None], u[r, n][None, None], cfg)[0, 0] for n in range(300)] for r in range(4)]
    )
    assert (batched == one).all()


def test_choose_none_without_candidates() -> None:
    assert attr.choose(np.zeros((2, 5, 5), np.float32), np.array([0.3, 0.9]), R2).tolist() == [attr.NONE] * 2


def test_underflow_fallback() -> None:
    """c1 = 1e-3: every D(d) of the window underflows; the log-domain redo keeps eq. 1's
    limit: only the nearest candidates, in proportion to their pheromone."""
    cfg = SensingConfig(radius=2, c1=1e-3)
    assert np.exp(attr.log_kernel(cfg)).reshape(5, 5)[1, 2] == 0.0  # really underflows
    n = 40_000
    window = np.broadcast_to(_window({(-1, 0): 1.0, (0, 1): 3.0, (1, 1): 100.0, (2, 0): 1e6}), (n, 5, 5))
    pick = attr.choose(window, rng.uniform(11, np.arange(n), 0, rng.ATTRACTOR), cfg)
    assert set(np.unique(pick)) == {flat(-1, 0), flat(0, 1)}
    share = (pick == flat(0, 1)).mean()
    assert abs(share - 0.75) < 5 * math.sqrt(0.75 * 0.25 / n)
    assert attr.choose(window[:1], np.array([0.0]), cfg)[0] == flat(-1, 0)


def test_underflow_only_where_needed() -> None:
    """In one batch: a window with representable weights, one whose weights all underflow
    in float32 (cells two away at c1 = 0.05) and one with no candidate."""
    cfg = SensingConfig(radius=2, c1=0.05)
    normal = _window({(-1, 0): 1.0})
    far = _window({(-2, 0): 1.0, (0, 2): 1.0})
    n = 20_000
    window = np.stack([normal, far, np.zeros_like(normal)] * n)
    pick = attr.choose(window, rng.uniform(5, np.arange(3 * n), 0, rng.ATTRACTOR), cfg).reshape(n, 3)
    assert (pick[:, 0] == flat(-1, 0)).all()
    assert set(np.unique(pick[:, 1])) == {flat(-2, 0), flat(0, 2)}
    assert abs((pick[:, 1] == flat(0, 2)).mean() - 0.5) < 5 * math.sqrt(0.25 / n)
    assert (pick[:, 2] == attr.NONE).all()


def test_simulator_attractors_are_free_pheromone_cells_in_range() -> None:
    shape = load_shape("1")
    cfg = SirlConfig()
    sim = Simulator(shape, cfg, [0, 1, 2])
    policy = DC()
    for _ in range(25):
        view = sim.step(policy)[0]
        r, a = np.nonzero(view.has_attractor)
        cell = view.attractor[r, a]
        assert (view.occ[r, cell[:, 0], cell[:, 1]] == rules.EMPTY).all()  # never own/occupied
        assert (view.pheromone[r, cell[:, 0], cell[:, 1]] > 0).all()
        assert (np.abs(cell - view.pos[r, a]).max(axis=-1) <= cfg.sensing.radius).all()
        assert ((cell >= 0) & (cell < 28)).all()


def test_one_agent_view_equals_its_row_of_the_simulators() -> None:
    """An agent process builds its view with View.perceived from its own cell, block and
    window (R = N = 1): the same attractor, bits and state as its row of the batched view."""
    shape, cfg = load_shape("1"), SirlConfig()
    sim = Simulator(shape, cfg, [0, 1])
    policy = DC()
    for _ in range(6):
        sim.step(policy)
    view = sim.sense()
    window = windows(medium.candidates(view.pheromone, view.occ != rules.EMPTY), view.pos, cfg.sensing.radius)
    for r in range(2):
        for i in range(0, shape.agents, 7):
            one = View.perceived(
                step=view.step,
                seeds=view.seeds[r : r + 1],
                ids=view.ids[i : i + 1],
                pos=view.pos[r : r + 1, i : i + 1],
                block=view.block[r : r + 1, i : i + 1],
                window=window[r : r + 1, i : i + 1],
                labeled=shape.labeled,
                cfg=cfg,
            )
            assert one.occ is None and one.pheromone is None and one.alive.tolist() == [[True]]
            for field in ("attractor", "has_attractor", "nbrs", "inside", "state"):
                np.testing.assert_array_equal(getattr(one, field)[0, 0], getattr(view, field)[r, i], err_msg=field)
            assert one.uniform(rng.ACTION)[0, 0] == view.uniform(rng.ACTION)[r, i]


def test_window_offsets_match_flat_index() -> None:
    off = window_offsets(2)
    assert off[flat(-1, 0)].tolist() == [-1, 0] and off[flat(2, -1)].tolist() == [2, -1]
    assert off[len(off) // 2].tolist() == [0, 0]


@pytest.mark.parametrize("lead", [(1, 1), (3,), (2, 5), (4, 1, 3)])
def test_pick_is_take_along_axis(lead):
    """choose() picks a window's row and a row's cumulative weight by one fancy index: the
    same entries as np.take_along_axis, for any leading shape."""
    gen = np.random.default_rng(len(lead))
    a = gen.random((*lead, 6, 7))
    index = gen.integers(0, 6, lead)
    rows = np.take_along_axis(a, index[..., None, None], axis=-2)[..., 0, :]
    np.testing.assert_array_equal(attr._pick(a, index), rows)
    cum = a[..., 0]
    values = np.take_along_axis(cum, index[..., None], axis=-1)[..., 0]
    np.testing.assert_array_equal(attr._pick(cum, index), values)
