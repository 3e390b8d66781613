import numpy as np
import pytest

from app.learning.shapley import coalition_masks, exact_shapley


def test_additive_game_gives_each_player_its_own_value():
    contrib = np.array([1.0, -2.0, 0.5, 3.0, 0.0, 4.0])
    masks = coalition_masks(6)
    phi = exact_shapley(masks @ contrib)
    np.testing.assert_allclose(phi, contrib, atol=1e-12)


def test_efficiency_and_symmetry_on_an_interaction_game():
    rng = np.random.default_rng(0)
    masks = coalition_masks(6)
    # v(S) = (x0 and x1 both in S) * 6 + random additive part, vector valued (2 outputs)
    add = rng.normal(size=(6, 2))
    values = masks @ add + 6.0 * (masks[:, 0] * masks[:, 1])[:, None]
    phi = exact_shapley(values)
    np.testing.assert_allclose(phi.sum(0), values[-1] - values[0], atol=1e-12)
    np.testing.assert_allclose(phi[0] - add[0], phi[1] - add[1], atol=1e-12)  # the pair splits the bonus
    np.testing.assert_allclose(phi[0] - add[0], 3.0, atol=1e-12)


def test_rejects_non_power_of_two():
    with pytest.raises(ValueError, match="2\\^m"):
        exact_shapley(np.zeros((10, 3)))
