import numpy as np
import pytest

from app.learning.similarity import (SimilarityConfig, SimilarityResult, evaluate_similarity, normalise_graph,
                                     similarity_weights)
from learning.toy_env import ToyCompliance


def const_policy(value):
    return lambda obs: np.full(6, value, np.float32)


def test_identical_policy_gives_unit_graph_term_and_dimension_structure(toy_env_fn, tmp_path):
    cfg = SimilarityConfig(samples=3)
    progress = []
    res = evaluate_similarity(toy_env_fn, [("same", const_policy(0.5)), ("other", const_policy(-0.5))],
                              const_policy(0.5), cfg, on_progress=lambda done, total: progress.append((done, total)))
    # a first sign of life once the starts are sampled (a worker renews its job's lease on it), then one per unit
    assert progress == [(k, 9) for k in range(10)]
    assert res.dimensions == ["x", "y", "z", "alpha", "beta", "gamma"]
    g = np.asarray(res.graph_term)
    np.testing.assert_allclose(g[0], 1.0, atol=1e-9)
    # action j moves state j (and F_j = j + 6) most in the toy dynamics
    graph = np.asarray(res.graphs["same"])
    assert all(np.argmax(graph[j, :6]) == j for j in range(6))
    assert graph[0, 4] > 0.05  # the x -> beta coupling shows
    # N-step reward: a = +0.5 closes errors faster (higher return) than a = -0.5
    n = np.asarray(res.n_step_reward)
    assert np.all(n[0] > n[1])
    np.testing.assert_allclose(np.asarray(res.similarity), n + 100 * g)
    w = res.weight_matrix()
    np.testing.assert_allclose(w.sum(axis=0), 1.0)
    assert np.all(w[0] == 1.0)
    res.write(tmp_path / "s.json")
    again = SimilarityResult.read(tmp_path / "s.json")
    assert again.weights == res.weights and again.env_steps == res.env_steps > 0


def test_counterfactual_rollouts_restore_state():
    env = ToyCompliance()
    env.reset(seed=3)
    snap = env.get_state()
    a = [env.step(np.full(6, 0.3))[0] for _ in range(4)]
    env.set_state(snap)
    b = [env.step(np.full(6, 0.3))[0] for _ in range(4)]
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_weight_normalisations_and_all_equal_case():
    sim = np.array([[1.0, 2.0, 3.0, 0.0, 1.0, 5.0], [3.0, 2.0, 1.0, 0.0, 2.0, 5.0], [2.0, 2.0, 2.0, 0.0, 0.0, 5.0]])
    per_dim = similarity_weights(sim, "per_dimension")
    np.testing.assert_allclose(per_dim.sum(axis=0), 1.0)
    np.testing.assert_allclose(per_dim[:, 0], [0.0, 2 / 3, 1 / 3])
    np.testing.assert_allclose(per_dim[:, 1], 1 / 3)  # all equal: uniform
    per_src = similarity_weights(sim, "per_source")
    np.testing.assert_allclose(per_src.sum(axis=1), 1.0)
    np.testing.assert_allclose(per_src[0], np.array([1, 2, 3, 0, 1, 5]) / 12)


def test_graph_normalisations():
    g = np.array([[3.0, 4.0], [0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(np.linalg.norm(normalise_graph(g, "row")[[0, 2]], axis=1), 1.0)
    assert np.all(normalise_graph(g, "row")[1] == 0)
    np.testing.assert_allclose(np.linalg.norm(normalise_graph(g, "column"), axis=0), 1.0)


def test_bad_settings_name_the_field(toy_env_fn):
    with pytest.raises(ValueError, match="graph_norm"):
        evaluate_similarity(toy_env_fn, [], const_policy(0), SimilarityConfig(graph_norm="diag"))
    with pytest.raises(ValueError, match="weight_norm"):
        SimilarityConfig(weight_norm="x").validate()
