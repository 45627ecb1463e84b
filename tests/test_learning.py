"""Tests for app.learning: the strategies that pick which two behaviours the robot shows."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import LearningConfig, PaperStrategyConfig
from app.learning import (
    STRATEGIES,
    PaperStrategy,
    ThompsonStrategy,
    UniformStrategy,
    check_counts,
    empirical_best,
    fitness,
    make_strategy,
    posterior_prob_best,
)

ALL = [ThompsonStrategy(), PaperStrategy(), UniformStrategy()]
ALL_IDS = ["thompson", "paper", "uniform"]


def _paper(**kwargs: object) -> PaperStrategy:
    return PaperStrategy(config=PaperStrategyConfig(**kwargs))  # type: ignore[arg-type]


@st.composite
def node_counts(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(min_value=2, max_value=6))
    votes = np.array(
        draw(st.lists(st.floats(0, 200, allow_nan=False), min_size=n, max_size=n)), dtype=float
    )
    shares = np.array(draw(st.lists(st.floats(0, 1), min_size=n, max_size=n)), dtype=float)
    return votes * shares, votes


# --------------------------------------------------------------------------------------------
# The pair is always two different, valid behaviours


@pytest.mark.parametrize("strategy", ALL, ids=ALL_IDS)
@settings(max_examples=150, deadline=None)
@given(counts=node_counts(), seed=st.integers(0, 2**32 - 1))
def test_pair_is_two_different_valid_behaviours(strategy, counts, seed):
    wins, votes = counts
    first, second = strategy.choose_pair(wins, votes, np.random.default_rng(seed))
    assert isinstance(first, int) and isinstance(second, int)
    assert first != second
    assert 0 <= first < wins.size and 0 <= second < wins.size


@pytest.mark.parametrize(
    "strategy",
    [_paper(verify_partner="runner_up", explore_start=0.0, explore_end=0.0), *ALL],
    ids=["paper-runner-up-verify-only", *ALL_IDS],
)
def test_two_behaviours_work(strategy):
    rng = np.random.default_rng(3)
    for wins, votes in [([0, 0], [0, 0]), ([5, 1], [6, 6]), ([2, 2], [4, 4])]:
        for _ in range(50):
            assert sorted(strategy.choose_pair(wins, votes, rng)) == [0, 1]


@pytest.mark.parametrize("strategy", ALL, ids=ALL_IDS)
def test_same_seed_same_choices_and_different_seeds_differ(strategy):
    wins, votes = np.array([3.0, 5.5, 1.0, 2.0]), np.array([8.0, 9.0, 4.0, 5.0])

    def run(seed: int) -> list[tuple[int, int]]:
        rng = np.random.default_rng(seed)
        return [strategy.choose_pair(wins, votes, rng) for _ in range(40)]

    assert run(7) == run(7)
    assert run(7) != run(8)
    p1 = strategy.prob_best(wins, votes, 1, np.random.default_rng(5))
    assert p1 == strategy.prob_best(wins, votes, 1, np.random.default_rng(5))


def test_uniform_shows_every_ordered_pair_about_equally():
    rng = np.random.default_rng(11)
    strategy = UniformStrategy()
    wins, votes = np.array([30.0, 0.0, 0.0, 0.0]), np.array([30.0, 30.0, 30.0, 30.0])
    draws = 12000
    counts: dict[tuple[int, int], int] = {}
    for _ in range(draws):
        pair = strategy.choose_pair(wins, votes, rng)
        counts[pair] = counts.get(pair, 0) + 1
    assert len(counts) == 12
    expected = draws / 12
    sd = math.sqrt(draws * (1 / 12) * (11 / 12))
    assert all(abs(c - expected) < 4 * sd for c in counts.values())


# --------------------------------------------------------------------------------------------
# The paper's epsilon-greedy


def _explore_share_measured(strategy: PaperStrategy, duels: float, draws: int, seed: int):
    """Estimate the explore share from the pairs alone (not from the reported mode).

    Behaviour 0 is the clear empirical best. A verify pair always contains it; an explore
    pair (two random different of 4) contains it with probability 1/2. So
    P(pair contains 0) = (1 - e) + e/2 and e = 2 (1 - P). Returns (estimate, its sd).
    """
    votes = np.full(4, duels / 2)  # sum(votes) / 2 == duels
    wins = votes * np.array([0.9, 0.3, 0.3, 0.3])
    rng = np.random.default_rng(seed)
    hits = sum(0 in strategy.choose_pair(wins, votes, rng) for _ in range(draws))
    p_hat = hits / draws
    sd = 2 * math.sqrt(max(p_hat * (1 - p_hat), 1e-12) / draws)
    return 2 * (1 - p_hat), sd


def test_paper_explores_four_to_one_at_the_start():
    # With a very long half-life the share stays at its start value: 4:1 explore:verify.
    strategy = _paper(half_life_votes=1e12)
    share, sd = _explore_share_measured(strategy, duels=2.0, draws=8000, seed=1)
    assert abs(share - 0.8) < 4 * sd


def test_paper_explore_share_decreases_with_votes():
    strategy = PaperStrategy()  # defaults: 0.8 -> 0.2, half-life 12 duels
    early, sd_early = _explore_share_measured(strategy, duels=1.0, draws=8000, seed=2)
    half, sd_half = _explore_share_measured(strategy, duels=12.0, draws=8000, seed=3)
    late, sd_late = _explore_share_measured(strategy, duels=400.0, draws=8000, seed=4)
    assert early > half + 4 * math.hypot(sd_early, sd_half)
    assert half > late + 4 * math.hypot(sd_half, sd_late)
    # After one half-life the share is half way from 0.8 to 0.2; long after, at 0.2.
    assert abs(half - 0.5) < 4 * sd_half
    assert abs(late - 0.2) < 4 * sd_late
    assert early <= 0.8 + 4 * sd_early


def test_paper_reported_mode_matches_its_pairs():
    strategy = PaperStrategy()
    wins, votes = np.array([9.0, 1.0, 2.0, 1.0]), np.array([10.0, 5.0, 5.0, 4.0])
    rng = np.random.default_rng(9)
    modes = {"explore": 0, "verify": 0}
    for _ in range(3000):
        choice = strategy.choose(wins, votes, rng)
        modes[choice.mode] += 1
        if choice.mode == "verify":
            assert 0 in choice.pair
    share = modes["explore"] / 3000
    expected = strategy.explore_probability(votes.sum() / 2)
    assert abs(share - expected) < 4 * math.sqrt(expected * (1 - expected) / 3000)


def test_paper_explore_probability_endpoints():
    strategy = PaperStrategy()
    assert strategy.explore_probability(0) == pytest.approx(0.8)
    assert strategy.explore_probability(12) == pytest.approx(0.5)
    assert strategy.explore_probability(1e6) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="n_duels"):
        strategy.explore_probability(-1)


def test_paper_verify_random_partner_pairs_best_with_each_other_uniformly():
    strategy = _paper(explore_start=0.0, explore_end=0.0, verify_partner="random")
    wins, votes = np.array([1.0, 8.0, 3.0, 2.0]), np.array([6.0, 10.0, 6.0, 6.0])
    rng = np.random.default_rng(21)
    draws = 6000
    partners = {0: 0, 2: 0, 3: 0}
    firsts = 0
    for _ in range(draws):
        first, second = strategy.choose_pair(wins, votes, rng)
        assert 1 in (first, second)
        partners[second if first == 1 else first] += 1
        firsts += first == 1
    sd = math.sqrt(draws * (1 / 3) * (2 / 3))
    assert all(abs(c - draws / 3) < 4 * sd for c in partners.values())
    # The best is shown first only half the time (order is a fair coin).
    assert abs(firsts - draws / 2) < 4 * math.sqrt(draws / 4)


def test_paper_verify_runner_up_partner_is_second_best():
    strategy = _paper(explore_start=0.0, explore_end=0.0, verify_partner="runner_up")
    wins, votes = np.array([1.0, 8.0, 4.0, 2.0]), np.array([6.0, 10.0, 6.0, 6.0])
    rng = np.random.default_rng(22)
    for _ in range(200):
        assert sorted(strategy.choose_pair(wins, votes, rng)) == [1, 2]


def test_paper_runner_up_ignores_unvoted_and_falls_back_to_random():
    strategy = _paper(explore_start=0.0, explore_end=0.0, verify_partner="runner_up")
    rng = np.random.default_rng(23)
    # Behaviour 3 is unvoted: it has no fitness and cannot be the runner-up.
    wins, votes = np.array([1.0, 8.0, 4.0, 0.0]), np.array([6.0, 10.0, 6.0, 0.0])
    assert all(sorted(strategy.choose_pair(wins, votes, rng)) == [1, 2] for _ in range(100))
    # Only the best has votes: its partner is a random other behaviour.
    wins, votes = np.array([0.0, 3.0, 0.0, 0.0]), np.array([0.0, 4.0, 0.0, 0.0])
    partners = set()
    for _ in range(300):
        pair = strategy.choose_pair(wins, votes, rng)
        assert 1 in pair
        partners.add(pair[0] + pair[1] - 1)
    assert partners == {0, 2, 3}


def test_paper_verify_breaks_ties_at_random_and_without_votes_explores():
    strategy = _paper(explore_start=0.0, explore_end=0.0)
    rng = np.random.default_rng(24)
    # Behaviours 0 and 2 tie on fitness 0.75; each must get to be the verified best.
    wins, votes = np.array([3.0, 1.0, 3.0, 1.0]), np.array([4.0, 4.0, 4.0, 4.0])
    seen = {0: 0, 2: 0}
    for _ in range(2000):
        choice = strategy.choose(wins, votes, rng)
        assert choice.mode == "verify"
        assert 0 in choice.pair or 2 in choice.pair
        for b in (0, 2):
            seen[b] += b in choice.pair
    assert min(seen.values()) > 0.4 * 2000
    # No votes at all: nothing to verify, so it explores (and says so).
    zeros = np.zeros(4)
    assert all(strategy.choose(zeros, zeros, rng).mode == "explore" for _ in range(20))


def test_paper_best_is_empirical_with_lowest_index_ties():
    strategy = PaperStrategy()
    assert strategy.best([0, 0, 0, 0], [0, 0, 0, 0]) is None
    assert strategy.best([3, 1, 3, 1], [4, 4, 4, 4]) == 0
    # An unvoted behaviour is not the best, even though a 0-vote fitness could look like 1.
    assert strategy.best([0, 1, 0, 0], [0, 4, 3, 0]) == 1
    assert strategy.best([0.0, 2.0, 7.3, 0.5], [1.0, 4.0, 10.0, 1.0]) == 2


def test_paper_rejects_bad_config():
    with pytest.raises(ValueError, match="verify_partner"):
        _paper(verify_partner="best")
    with pytest.raises(ValueError, match="half_life_votes"):
        _paper(half_life_votes=0.0)
    with pytest.raises(ValueError, match="explore_start"):
        _paper(explore_start=1.5)


# --------------------------------------------------------------------------------------------
# Thompson sampling


def test_thompson_concentrates_on_a_clearly_better_behaviour():
    strategy = ThompsonStrategy()
    wins, votes = np.array([10.0, 85.0, 12.0, 9.0]), np.array([50.0, 100.0, 50.0, 50.0])
    rng = np.random.default_rng(31)
    pairs = [strategy.choose_pair(wins, votes, rng) for _ in range(2000)]
    assert sum(p[0] == 1 for p in pairs) / len(pairs) > 0.99
    # Without votes it spreads: every behaviour is shown first sometimes.
    zeros = np.zeros(4)
    firsts = {strategy.choose_pair(zeros, zeros, rng)[0] for _ in range(200)}
    assert firsts == {0, 1, 2, 3}


def test_thompson_second_candidate_follows_a_second_draw():
    # Behaviour 0 dominates; among the rest 2 is clearly the strongest challenger.
    strategy = ThompsonStrategy()
    wins, votes = np.array([190.0, 20.0, 120.0, 20.0]), np.array([200.0, 200.0, 200.0, 200.0])
    rng = np.random.default_rng(32)
    pairs = [strategy.choose_pair(wins, votes, rng) for _ in range(500)]
    assert all(p == (0, 2) for p in pairs)


def test_thompson_prior_shifts_the_posterior_mean_best():
    # Behaviour 0: 1 of 1; behaviour 1: 70 of 100. Flat prior mean: 2/3 vs ~0.696 -> 1.
    assert ThompsonStrategy().best([1, 70], [1, 100]) == 1
    # A prior that believes in success favours the thinly observed 0: (1+20)/(1+20+1) vs ~0.73.
    assert ThompsonStrategy(prior=(20.0, 1.0)).best([1, 70], [1, 100]) == 0
    assert ThompsonStrategy().best([0, 0, 0], [0, 0, 0]) is None


def test_thompson_rejects_bad_prior_and_draws():
    with pytest.raises(ValueError, match="prior"):
        ThompsonStrategy(prior=(0.0, 1.0))
    with pytest.raises(ValueError, match="prior"):
        ThompsonStrategy(prior=(1.0, math.inf))
    with pytest.raises(ValueError, match="draws"):
        ThompsonStrategy(draws=0)


def _bradley_terry_run(strategy, strengths, duels: int, seed: int):
    rng = np.random.default_rng(seed)
    n = len(strengths)
    wins, votes = np.zeros(n), np.zeros(n)
    for _ in range(duels):
        a, b = strategy.choose_pair(wins, votes, rng)
        a_wins = rng.random() < strengths[a] / (strengths[a] + strengths[b])
        wins[a if a_wins else b] += 1
        votes[[a, b]] += 1
    return wins, votes


def test_thompson_finds_the_best_behaviour_in_a_bradley_terry_simulation():
    strengths = [1.0, 2.0, 6.0, 3.0]  # behaviour 2 is best
    strategy = ThompsonStrategy()
    wins, votes = _bradley_terry_run(strategy, strengths, duels=200, seed=2024)
    assert strategy.best(wins, votes) == 2
    assert strategy.prob_best(wins, votes, 2, np.random.default_rng(0)) > 0.8
    # And it spent its duels on the contenders: the best appeared in most of them.
    assert votes[2] > 0.5 * 200
    # Not a lucky seed: across 10 seeds it names the best almost every time.
    named = [
        strategy.best(*_bradley_terry_run(strategy, strengths, duels=200, seed=s))
        for s in range(10)
    ]
    assert named.count(2) >= 9


# --------------------------------------------------------------------------------------------
# prob_best


@pytest.mark.parametrize("strategy", ALL, ids=ALL_IDS)
def test_prob_best_without_votes_is_one_over_n(strategy):
    zeros = np.zeros(4)
    rng = np.random.default_rng(41)
    probs = [strategy.prob_best(zeros, zeros, b, rng) for b in range(4)]
    sd = math.sqrt(0.25 * 0.75 / 4000)
    assert all(abs(p - 0.25) < 5 * sd for p in probs)


@pytest.mark.parametrize("strategy", ALL, ids=ALL_IDS)
def test_prob_best_for_a_dominant_behaviour_is_near_one(strategy):
    wins, votes = np.array([20.0, 180.0, 30.0]), np.array([200.0, 200.0, 200.0])
    rng = np.random.default_rng(42)
    assert strategy.prob_best(wins, votes, 1, rng) > 0.999
    assert strategy.prob_best(wins, votes, 0, rng) < 0.001


def test_prob_best_sums_to_one_and_ranks_like_the_evidence():
    wins, votes = np.array([4.0, 6.0, 2.0]), np.array([8.0, 9.0, 7.0])
    probs = [
        posterior_prob_best(wins, votes, b, np.random.default_rng(43), draws=20000)
        for b in range(3)
    ]
    # Same seed -> the same joint draws, so the three shares partition them exactly.
    assert sum(probs) == pytest.approx(1.0)
    assert probs[1] > probs[0] > probs[2]


def test_prob_best_rejects_a_bad_behaviour_index():
    with pytest.raises(ValueError, match=r"behavior must be in 0\.\.2"):
        ThompsonStrategy().prob_best([0, 0, 0], [0, 0, 0], 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="integer"):
        ThompsonStrategy().prob_best([0, 0, 0], [0, 0, 0], 1.5, np.random.default_rng(0))


# --------------------------------------------------------------------------------------------
# Inputs, fitness, registry


@pytest.mark.parametrize(
    ("wins", "votes", "message"),
    [
        ([1, 2], [2, 2, 2], "differ in length"),
        ([[1, 2]], [[2, 2]], "1-D"),
        ([1], [2], "at least 2 behaviours"),
        ([1, math.nan], [2, 2], "finite"),
        ([1, 1], [2, math.inf], "finite"),
        ([3, 1], [2, 2], "behaviour 0 has wins=3.0 > votes=2.0"),
        ([-1, 1], [2, 2], "wins must be >= 0"),
        ([0, 0], [-2, 2], "votes must be >= 0"),
    ],
)
@pytest.mark.parametrize("strategy", ALL, ids=ALL_IDS)
def test_bad_counts_are_rejected_with_a_clear_message(strategy, wins, votes, message):
    rng = np.random.default_rng(0)
    message = re.escape(message)
    with pytest.raises(ValueError, match=message):
        strategy.choose_pair(wins, votes, rng)
    with pytest.raises(ValueError, match=message):
        strategy.best(wins, votes)
    with pytest.raises(ValueError, match=message):
        strategy.prob_best(wins, votes, 0, rng)


def test_rounding_slack_is_accepted_and_clipped():
    wins, votes = check_counts([1.0 + 1e-12, -1e-13], [1.0, 3.0])
    assert wins[0] == 1.0 and wins[1] == 0.0 and votes.tolist() == [1.0, 3.0]


def test_fitness_is_wins_over_votes_and_nan_when_unvoted():
    fit = fitness([3.0, 0.0, 1.5], [4.0, 0.0, 6.0])
    assert fit[0] == 0.75 and math.isnan(fit[1]) and fit[2] == 0.25
    assert empirical_best([3.0, 0.0, 1.5], [4.0, 0.0, 6.0]) == 0


def test_empirical_best_breaks_a_fitness_tie_by_more_votes_then_lowest_index():
    # 1/1 and 3/3 both have fitness 1.0: the one with more evidence is named
    assert empirical_best([1.0, 3.0, 0.0], [1.0, 3.0, 2.0]) == 1
    assert empirical_best([2.0, 1.0, 2.0], [2.0, 1.0, 2.0]) == 0
    # the paper strategy and the context map name the same behaviour
    assert PaperStrategy().best([1.0, 3.0, 0.0], [1.0, 3.0, 2.0]) == 1


@pytest.mark.parametrize("name", ["thompson", "paper", "uniform"])
def test_make_strategy_builds_the_named_strategy(name):
    strategy = make_strategy(LearningConfig(strategy=name))
    assert strategy.name == name
    assert name in STRATEGIES


def test_make_strategy_passes_config_through():
    config = LearningConfig(
        strategy="paper",
        prior=(2.0, 3.0),
        paper=PaperStrategyConfig(explore_start=0.6, verify_partner="runner_up"),
    )
    strategy = make_strategy(config)
    assert isinstance(strategy, PaperStrategy)
    assert strategy.explore_probability(0) == pytest.approx(0.6)
    assert strategy.config.verify_partner == "runner_up"
    thompson = make_strategy(LearningConfig(prior=(2.0, 3.0)))
    assert isinstance(thompson, ThompsonStrategy) and thompson.prior == (2.0, 3.0)
    assert make_strategy().name == "thompson"


def test_make_strategy_rejects_an_unknown_name_listing_the_known_ones():
    with pytest.raises(ValueError, match=r"'greedy'.*known: paper, thompson, uniform"):
        make_strategy(LearningConfig(strategy="greedy"))
