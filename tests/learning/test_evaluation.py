"""Episodes to threshold: the issue's reading and the after-warm-up reading of fig8."""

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
