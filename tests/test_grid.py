"""Level 2: the grid's neighbours equal the brute-force twin's, on the edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import binned_backend, brute_pairs
from hybridfluid.grid import MAX_CELLS, counting_sort, make_grid, neighbour_pairs


def grid_pairs(x: np.ndarray, h: float, lo, hi) -> set[tuple[int, int]]:
    """Neighbour pairs found through the grid, as particle ids (not sorted slots)."""
    b, _ = binned_backend(x, np.zeros_like(x), h, lo, hi)
    si, sj = neighbour_pairs(b.cur.pos, b.grid, b.start, b.cell, h * h)
    ids = b.cur.ids
    return set(zip(ids[si].tolist(), ids[sj].tolist(), strict=True))


def check(x, h, lo=(0, 0, 0), hi=(1, 1, 1)):
    found = grid_pairs(x, h, lo, hi)
    expect = brute_pairs(x, h)
    assert found == expect
    return expect


def test_random_points(rng):
    x = rng.uniform(0, 1, (1500, 3))
    assert len(check(x, 0.08)) > 1000


def test_points_on_cell_boundaries():
    # a lattice whose spacing equals the cell edge: every point sits on a cell face
    h = 0.1
    axis = np.arange(0, 1.0001, h / 2)
    x = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    x = np.clip(x, 0, 1)
    # compare against h slightly enlarged so that pairs at exactly h/2 multiples count
    assert len(check(x, h * 1.0000001)) > 0


def test_points_on_the_walls_and_corners(rng):
    x = rng.uniform(0, 1, (400, 3))
    x[:100, 0] = 0.0
    x[100:200, 1] = 1.0
    x[200:210] = [1.0, 1.0, 1.0]
    x[210:220] = [0.0, 0.0, 0.0]
    check(x, 0.15)


def test_clustered_points_leave_empty_cells(rng):
    x = np.concatenate([rng.normal(0.2, 0.01, (300, 3)), rng.normal(0.8, 0.01, (300, 3))])
    x = np.clip(x, 0, 1)
    pairs = check(x, 0.05)
    assert all((i < 300) == (j < 300) for i, j in pairs)  # the clusters do not touch


def test_single_particle_and_empty_neighbourhood():
    x = np.array([[0.5, 0.5, 0.5]])
    assert check(x, 0.1) == set()
    x2 = np.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9]])
    assert check(x2, 0.1) == set()


def test_h_changed_between_steps(rng):
    # the same backend, re-binned with another h and another box: the grid follows
    x = rng.uniform(0, 1, (800, 3))
    b, _ = binned_backend(x, np.zeros_like(x), 0.05, (0, 0, 0), (1, 1, 1))
    for h, hi in [(0.12, (1, 1, 1)), (0.031, (1, 1, 1)), (0.09, (1.5, 1.2, 1.0))]:
        b.bin(h, np.zeros(3), np.array(hi, float))
        assert b.grid.inv_cell <= 1 / h + 1e-12
        si, sj = neighbour_pairs(b.cur.pos, b.grid, b.start, b.cell, h * h)
        ids = b.cur.ids
        assert set(zip(ids[si].tolist(), ids[sj].tolist(), strict=True)) == brute_pairs(x, h)


def test_counting_sort_is_a_stable_permutation(rng):
    x = rng.uniform(0, 1, (1000, 3))
    b, _ = binned_backend(x, np.zeros_like(x), 0.1, (0, 0, 0), (1, 1, 1))
    assert sorted(b.perm.tolist()) == list(range(1000))
    assert np.all(np.diff(b.cell) >= 0)
    assert b.start[-1] == 1000 and np.all(np.diff(b.start.astype(np.int64)) >= 0)
    for c in np.unique(b.cell):  # stable: within a cell, original order is kept
        members = b.perm[b.start[c] : b.start[c + 1]]
        assert np.all(np.diff(members) > 0)
    np.testing.assert_array_equal(b.cur.pos, x[b.perm].T)


def test_counting_sort_gives_the_same_slots_whatever_the_row_order(rng):
    """Within a cell the slots are in particle-id order, so sorting rows that come in another
    order (the previous step's sorted order) gives the same particle in every slot: the
    engine's sums, to the bit, do not depend on where a call into it began."""
    x = rng.uniform(0, 1, (2000, 3))
    g = make_grid(np.zeros(3), np.ones(3), 0.1)

    def slots(pos, ids):
        n = pos.shape[1]
        start = np.zeros(g.n_cells + 1, dtype=np.uint32)
        perm, cell, cell_of, by_id = (np.zeros(n, dtype=np.int64) for _ in range(4))
        fill = np.zeros(g.n_cells, dtype=np.uint32)
        counting_sort(pos, ids, g, start, perm, cell, cell_of, fill, by_id)
        return ids[perm], start.copy()

    ids = np.arange(2000, dtype=np.int64)
    shuffle = rng.permutation(2000)
    a, start_a = slots(np.ascontiguousarray(x.T), ids)
    b, start_b = slots(np.ascontiguousarray(x[shuffle].T), ids[shuffle])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(start_a, start_b)
    for c in range(g.n_cells):
        assert np.all(np.diff(a[start_a[c] : start_a[c + 1]]) > 0)


@pytest.mark.parametrize("h", [0.01, 0.1, 0.33, 2.0])
def test_cell_edge_at_least_h(h):
    g = make_grid(np.zeros(3), np.array([1.0, 0.7, 0.8]), h)
    assert 1.0 / g.inv_cell >= h
    assert g.nx >= 3 and g.ny >= 3 and g.nz >= 3


def test_tiny_h_in_a_huge_box_caps_the_cell_count():
    g = make_grid(np.zeros(3), np.array([100.0, 100.0, 100.0]), 1e-3)
    assert g.n_cells <= MAX_CELLS
    assert 1.0 / g.inv_cell >= 1e-3
