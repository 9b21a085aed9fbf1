import numpy as np
import pytest

import formation_jax as fj
from formation_jax._loop import make_solver, solve_numpy, weight_matrix


def test_mesh_numbering_and_predecessors():
    g = fj.mesh((3, 2))
    assert g.num_agents == 6 and g.leaders.tolist() == [True] + [False] * 5
    # C order: agent 3 is grid (1, 1); it receives from (0, 1) = 1 and (1, 0) = 2.
    assert sorted(g.predecessors(3).tolist()) == [1, 2]
    assert g.predecessors(1).tolist() == [0] and g.predecessors(2).tolist() == [0]
    assert g.in_degree.tolist() == [0, 1, 1, 2, 1, 2]
    np.testing.assert_allclose(g.formation[3], [10.0, 20.0, 0.0])
    np.testing.assert_allclose(g.formation[5], [20.0, 20.0, 0.0])
    e = np.nonzero((g.dst == 3) & (g.src == 2))[0][0]
    np.testing.assert_allclose(g.edge_offsets[e], [0.0, 20.0, 0.0])  # Delta along axis 2


def test_mesh_3d_default_offsets_and_ravel_order():
    g = fj.mesh((4, 4, 3))
    idx = (2, 1, 2)
    i = np.ravel_multi_index(idx, (4, 4, 3))
    np.testing.assert_allclose(g.formation[i], [20.0, 20.0, 30.0])
    assert sorted(g.predecessors(i).tolist()) == sorted(
        np.ravel_multi_index(tuple(np.array(idx) - np.eye(3, dtype=int)[k]), (4, 4, 3)) for k in range(3)
    )


def test_chain_and_parse_mesh():
    g = fj.chain(5, offset=[1.0, 2.0])
    assert g.n == 2 and g.predecessors(4).tolist() == [3]
    assert fj.graphs.parse_mesh("4x4x3") == (4, 4, 3)
    assert fj.graphs.parse_mesh("16") == (16,)
    with pytest.raises(ValueError, match="mesh"):
        fj.graphs.parse_mesh("3xa")
    with pytest.raises(ValueError, match="positive"):
        fj.graphs.parse_mesh("0x2")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(num_agents=3, edges=[(1, 0), (2, 1)], offsets=np.ones((2, 3)), leaders=()), "at least one leader"),
        (dict(num_agents=3, edges=[(1, 0)], offsets=np.ones((1, 3))), "follower 2 cannot be reached"),
        (dict(num_agents=3, edges=[(1, 0), (2, 2)], offsets=np.ones((2, 3))), "self-loop at agent 2"),
        (dict(num_agents=3, edges=[(1, 0), (1, 0), (2, 1)], offsets=np.ones((3, 3))), "duplicate edge"),
        (dict(num_agents=3, edges=[(1, 0), (2, 1)], offsets=np.ones((3, 3))), r"shape \(E, n\)"),
        (
            dict(num_agents=3, edges=[(1, 0), (2, 1), (2, 0)], offsets=[[1.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]]),
            "inconsistent around a cycle",
        ),
        (dict(num_agents=2, edges=[(0, 1)], offsets=np.ones((1, 3)), leaders=(0, 1)), "edge into leader"),
        (dict(num_agents=2, edges=[(1, 5)], offsets=np.ones((1, 3))), "outside"),
    ],
)
def test_from_edges_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        fj.from_edges(**kwargs)


def test_mesh_offsets_wrong_length():
    with pytest.raises(ValueError, match=r"shape \(2, n\)"):
        fj.mesh((3, 2), offsets=np.ones((3, 3)))
    with pytest.raises(ValueError, match="length n=3"):
        fj.mesh((3, 2), offsets=np.ones((2, 2)), n=3)


def test_from_edges_cycle_and_levels():
    # Followers 1 and 2 listen to each other and to the leader: a directed cycle.
    g = fj.from_edges(3, [(1, 0), (2, 0), (1, 2), (2, 1)], [[1.0, 0, 0], [2.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0]])
    assert not g.is_acyclic
    np.testing.assert_allclose(g.formation, [[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    dag = fj.from_edges(4, [(1, 0), (2, 1), (3, 1), (3, 2)], np.zeros((4, 3)))
    assert dag.levels.tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("shape", [(3, 2), (4, 4, 3), (7,), (1, 6), (2, 3, 1, 4), (9, 3)])
def test_loop_solvers_exact(shape):
    g = fj.mesh(shape, offsets=np.ones((len(shape), 3)))
    b = np.random.default_rng(1).normal(size=(g.num_agents, 3))
    exact = np.linalg.solve(np.eye(g.num_agents) - weight_matrix(g), b)
    for method in ("auto", "levels", "dense"):
        a = np.asarray(make_solver(g, method)(b))
        np.testing.assert_allclose(a, exact, rtol=0, atol=1e-12 * np.abs(exact).max())
    np.testing.assert_allclose(solve_numpy(g, b), exact, rtol=0, atol=1e-12 * np.abs(exact).max())
    np.testing.assert_allclose(solve_numpy(g, b[:, 0]), exact[:, 0], rtol=0, atol=1e-12 * np.abs(exact).max())


def test_loop_solver_general_digraphs():
    cyc = fj.from_edges(4, [(1, 0), (2, 1), (1, 2), (3, 2), (3, 0)], np.zeros((5, 3)))
    dag = fj.from_edges(5, [(1, 0), (2, 0), (3, 1), (3, 2), (4, 3), (4, 0)], np.zeros((6, 3)), leaders=(0,))
    for g, kind in ((cyc, "DenseSolver"), (dag, "LevelSolver")):
        s = make_solver(g)
        assert type(s).__name__ == kind
        b = np.random.default_rng(2).normal(size=(g.num_agents, 3))
        exact = np.linalg.solve(np.eye(g.num_agents) - weight_matrix(g), b)
        np.testing.assert_allclose(np.asarray(s(b)), exact, atol=1e-12)
        np.testing.assert_allclose(solve_numpy(g, b), exact, atol=1e-12)
    with pytest.raises(ValueError, match="acyclic"):
        make_solver(cyc, "levels")
