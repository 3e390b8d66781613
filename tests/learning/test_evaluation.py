"""Episodes to threshold: the issue's reading and the after-warm-up reading of fig8."""

import numpy as np

from app.learning.evaluation import episodes_to_threshold, threshold_of


def test_threshold_reading_for_negative_returns():
    assert threshold_of(-20.0) == -22.0
    assert threshold_of(20.0) == 18.0


def test_warmup_luck_counts_only_without_after():
    # a lucky warm-up episode reaches the threshold at once; learning reaches -10 from episode 16 on
    returns = [-10.0] + [-30.0] * 14 + [-10.0] * 20
    assert episodes_to_threshold(returns, -12.0) == 1
    # the trailing mean of 10 reaches -12 once at most one -30 is left in it: episodes 15..24, i.e. 24
    assert episodes_to_threshold(returns, -12.0, after=10) == 24
    assert episodes_to_threshold(returns, -5.0, after=10) is None


def test_fig8_summary_ratios_from_runs():
    from app.learning.experiments import summarise_fig8
    from app.learning.wdpd import METHODS

    warm = [-30.0] * 10
    fast = warm + [-10.0] * 40          # reaches -10 right after the warm-up
    slow = warm + [-20.0] * 30 + [-10.0] * 10  # direct: reaches its final (-10) only at the end
    runs = [{"method": m, "seed": s, "returns": slow if m == "direct" else fast,
             "evaluation": {"success_rate": 1.0, "mean_force_n": 0.1, "mean_return": -10.0}, "wall_s": 1.0}
            for m in METHODS for s in range(2)]
    curves, summary, headline = summarise_fig8(runs, warmup=10)
    assert headline["direct_final_return"] == -10.0 and headline["threshold"] == -11.0
    assert summary["wdpd"]["episodes_to_direct_final_mean_curve"] == 20
    assert summary["direct"]["episodes_to_direct_final_mean_curve"] == 50
    assert headline["ratio_direct_over_wdpd_to_direct_final"] == 2.5
    assert headline["wdpd_final_ge_direct"] and headline["wdpd_success_rate_mean"] == 1.0
    assert len(curves["wdpd"]["mean"]) == 50


def test_source_and_seed_spread_separates_sources_from_seeds():
    from app.learning.experiments import source_and_seed_spread

    # two seeds, three sources: sources differ by 10 in total Sim, seeds by 1
    sims = [{"similarity": [[5.0, 5.0], [0.0, 0.0], [-5.0, -5.0]]},
            {"similarity": [[6.0, 5.0], [1.0, 0.0], [-4.0, -5.0]]}]
    spread = source_and_seed_spread(sims)
    assert spread["rank_per_seed"] == [[1, 2, 3], [1, 2, 3]]
    assert spread["between_seeds_std"] == 0.5
    assert abs(spread["between_sources_std"] - np.std([10.5, 0.5, -9.5])) < 1e-12
    assert spread["ratio"] > 10
    # a seed that shifts every source alike is not seed noise for eq. 20: the centred spread removes it
    shifted = [sims[0], {"similarity": [[15.0, 15.0], [10.0, 10.0], [5.0, 5.0]]}]
    spread = source_and_seed_spread(shifted)
    assert spread["between_seeds_std"] == 10.0 and spread["between_seeds_std_centred"] == 0.0
    assert spread["ratio_centred"] is None  # no seed noise left to compare with
    # one seed: no seed spread to compare against
    assert source_and_seed_spread(sims[:1])["ratio"] is None


def test_concurrent_evaluation_gives_the_same_numbers_in_a_pool_and_in_this_process():
    """16 episodes in all: the pool's size (2 spawned processes); 4: this process alone. Each start
    resets from its own seed, so where an evaluation ran changes none of its numbers."""
    from app.control.schedule import GainSchedule
    from app.learning.evaluation import evaluate_concurrently
    from app.learning.schedule_episodes import POOL_MIN_EPISODES
    from app.presets import preset
    from app.sim.env import default_gains

    obj = preset("A", 3).assembly
    gains = default_gains(obj).as_dict()

    def tasks(starts: int) -> dict:
        return {"constant": {"object": obj.to_dict(), "gains": gains, "starts": starts, "policy": None},
                "schedule": {"object": obj.to_dict(), "gains": gains, "starts": starts,
                             "policy": {"schedule": GainSchedule.constant(0.7).to_dict()}}}

    assert 2 * 8 >= POOL_MIN_EPISODES > 2 * 2
    pooled, alone = evaluate_concurrently(tasks(8), processes=2), evaluate_concurrently(tasks(8), processes=1)
    assert pooled == alone
    small = evaluate_concurrently(tasks(2), processes=2)  # in this process: the same starts' numbers
    assert all(small[k]["per_start"] == {m: v[:2] for m, v in alone[k]["per_start"].items()} for k in small)
