import numpy as np
import pytest

from app.learning.similarity import (SimilarityConfig, SimilarityResult, evaluate_similarity, normalise_graph,
                                     result_from_samples, similarity_weights)
from learning.toy_env import ToyCompliance


def const_policy(value):
    return lambda obs: np.full(6, value, np.float32)


OLD_READING = SimilarityConfig(samples=8, graph_domain="target", shapley="abs", upsilon=100.0, contact_threshold_n=0.0)
"""Step 5's reading (every graph in the target env, |phi|, upsilon 100): the property tests fail on it."""
PI = np.array([0.5, 0.3, 0.6, 0.4, 0.2, 0.7], np.float32)


def pi(obs):
    """A state-dependent policy of positive revisions, different per dimension."""
    return PI * np.tanh(np.abs(obs[:6]) * 3)


def target_actor(obs):
    """Stands for the target's random initial actor (only graph_domain 'target' uses it)."""
    return np.sin(obs[:6] * 3 + np.arange(6)).astype(np.float32)


class PermutedToy(ToyCompliance):
    """A toy domain whose action components are permuted: its action j acts on dimension perm[j]."""

    def __init__(self, perm, **kw):
        super().__init__(**kw)
        self.perm = np.asarray(perm)

    def step(self, action):
        return super().step(np.asarray(action)[self.perm])


def test_algorithm_1_structure_progress_and_round_trip(toy_env_fn, tmp_path):
    cfg = SimilarityConfig(samples=3, graph_domain="target", shapley="abs", upsilon=100.0)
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
    assert again.intervals == res.intervals


def test_identical_domain_gives_graph_term_1_and_the_top_rank():
    sources = [("self", pi, ToyCompliance), ("stiffer", pi, lambda: ToyCompliance(stiffness=[1.6] * 6)),
               ("slower", pi, lambda: ToyCompliance(gain=0.2))]
    res = evaluate_similarity(ToyCompliance, sources, cfg=SimilarityConfig(samples=8))
    np.testing.assert_allclose(res.graph_term[0], 1.0, atol=1e-9)
    total = np.asarray(res.similarity).sum(axis=1)
    assert total[0] > max(total[1:])
    old = evaluate_similarity(ToyCompliance, [s[:2] for s in sources], target_actor, OLD_READING)
    assert not np.allclose(old.graph_term[0], 1.0, atol=1e-9)  # the old reading misses the property
    assert not np.asarray(old.similarity).sum(axis=1)[0] > max(np.asarray(old.similarity).sum(axis=1)[1:])


def test_a_negated_policy_ranks_below_the_original_per_dimension():
    sources = [("original", pi, ToyCompliance), ("negated", lambda obs: -pi(obs), ToyCompliance)]
    sim = np.asarray(evaluate_similarity(ToyCompliance, sources, cfg=SimilarityConfig(samples=8)).similarity)
    assert np.all(sim[0] > sim[1])
    old = np.asarray(evaluate_similarity(ToyCompliance, [s[:2] for s in sources], target_actor, OLD_READING).similarity)
    assert not np.all(old[0] > old[1])


def test_a_shuffled_dimension_source_ranks_below_the_original_per_dimension():
    perm = np.roll(np.arange(6), 1)  # a derangement: every dimension moves
    inverse = np.argsort(perm)
    shuffled = lambda obs: pi(obs)[inverse]  # acts in its permuted domain as pi acts in the target
    sources = [("original", pi, ToyCompliance), ("shuffled", shuffled, lambda: PermutedToy(perm))]
    res = evaluate_similarity(ToyCompliance, sources, cfg=SimilarityConfig(samples=8))
    sim = np.asarray(res.similarity)
    assert np.all(sim[0] > sim[1])
    assert np.all(np.asarray(res.graph_term)[1] < 0.9)
    old = np.asarray(evaluate_similarity(ToyCompliance, [s[:2] for s in sources], target_actor, OLD_READING).similarity)
    assert not np.all(old[0] > old[1])


def test_bootstrap_intervals_bracket_the_estimates_and_are_seeded():
    sources = [("self", pi, ToyCompliance), ("stiffer", pi, lambda: ToyCompliance(stiffness=[1.6] * 6))]
    cfg = SimilarityConfig(samples=6, bootstrap=50)
    a = evaluate_similarity(ToyCompliance, sources, cfg=cfg)
    b = evaluate_similarity(ToyCompliance, sources, cfg=cfg)
    assert a.intervals == b.intervals
    assert set(a.intervals) == {"similarity", "n_step_reward", "graph_term", "weights"}
    for key, iv in a.intervals.items():
        iv = np.asarray(iv)
        assert iv.shape == (2, 6, 2)
        assert np.all(iv[..., 0] <= iv[..., 1] + 1e-12)
    iv = np.asarray(a.intervals["n_step_reward"])
    n = np.asarray(a.n_step_reward)
    assert np.all((iv[..., 0] <= n + 1e-9) & (n <= iv[..., 1] + 1e-9))
    assert isinstance(a.settings["upsilon_value"], float) and a.settings["upsilon"] == "auto"


def test_parts_combine_into_the_joint_evaluation():
    """Per-source runs recombined from their per-start values equal one run over all sources."""
    sources = [("self", pi, ToyCompliance), ("stiffer", pi, lambda: ToyCompliance(stiffness=[1.6] * 6))]
    cfg = SimilarityConfig(samples=4, bootstrap=20)
    joint = evaluate_similarity(ToyCompliance, sources, cfg=cfg)
    parts = [evaluate_similarity(ToyCompliance, [s], cfg=cfg) for s in sources]
    per_start = {k: [p.per_start[k][0] for p in parts] for k in ("n_step", "phi_graph", "phi_ref")}
    combined = result_from_samples([s[0] for s in sources], per_start, parts[0].settings)
    np.testing.assert_allclose(combined.weights, joint.weights)
    np.testing.assert_allclose(combined.intervals["weights"], joint.intervals["weights"])


def test_old_records_without_intervals_still_load():
    old = {"sources": ["a"], "dimensions": list("xyzabc"), "n_step_reward": [[0.0] * 6], "graph_term": [[1.0] * 6],
           "similarity": [[1.0] * 6], "weights": [[1.0] * 6], "graphs": {}, "settings": {}, "env_steps": 1, "wall_s": 0.1}
    res = SimilarityResult.from_dict(old)
    assert res.intervals == {} and res.per_start == {}
    assert res.reweighted("per_source").weights == [[1 / 6] * 6]


def test_source_domain_needs_each_sources_env():
    with pytest.raises(ValueError, match="sources"):
        evaluate_similarity(ToyCompliance, [("a", pi)])
    with pytest.raises(ValueError, match="target_policy"):
        evaluate_similarity(ToyCompliance, [("a", pi)], cfg=SimilarityConfig(graph_domain="target"))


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
    for field, value in [("weight_norm", "x"), ("graph_domain", "both"), ("shapley", "square"), ("upsilon", "big"),
                         ("bootstrap", -1), ("confidence", 1.5), ("contact_threshold_n", -1.0), ("episodes", 0)]:
        with pytest.raises(ValueError, match=field):
            SimilarityConfig(**{field: value}).validate()


def test_upsilon_rules_balance_what_they_say():
    from app.learning.similarity_stats import upsilon_value

    n = np.array([[-10.0, -30.0], [-20.0, -50.0]])  # sources x dimensions
    term = np.array([[1.0, 0.5], [0.0, -0.5]])
    assert upsilon_value(100.0, n, term) == 100.0
    # magnitude rule: mean|N| = 27.5, mean|term| = 0.5
    assert upsilon_value("auto", n, term) == pytest.approx(55.0)
    # spread rule: std over sources of N (5, 10) against of the term (0.5, 0.5), averaged over dimensions
    assert upsilon_value("spread", n, term) == pytest.approx(7.5 / 0.5)
    # one source has no spread: the magnitude rule
    assert upsilon_value("spread", n[:1], term[:1]) == pytest.approx(upsilon_value("auto", n[:1], term[:1]))
