"""Choosing the two behaviours to show in a context: a dueling-bandit problem per map node.

Each node of the context map keeps two float arrays of shape ``(n_behaviors,)``:

* ``wins[b]`` -- positive votes for behaviour ``b`` (neighbourhood-weighted, so fractional);
* ``votes[b]`` -- votes behaviour ``b`` took part in (also weighted).

The paper's fitness of a behaviour is ``wins / votes`` (:func:`fitness`, NaN where a behaviour
has no votes). A :class:`Strategy` turns those two arrays into the pair of *different*
behaviours the robot shows next, names the behaviour it believes best, and says how sure it is.
Three strategies are registered in :data:`STRATEGIES` and built from the config with
:func:`make_strategy`:

``thompson`` (the default)
    Beta-Bernoulli Thompson sampling on the same wins/votes statistic. In simulation with
    Bradley-Terry participants fitted to the paper's win rates it finds the true best behaviour
    more often than the paper's schedule, with less regret (docs/experiment.md has the
    100-seed comparison).
``paper``
    The paper's epsilon-greedy explore/verify schedule, for reproducing the paper.
``uniform``
    A uniformly random pair, for pure data collection (no adaptivity, so the vote counts are
    not shaped by what the robot already believes).

This module is plain numpy: no hardware, py_trees or pluggy, so it can be used from a notebook
or a simulation. Every random choice takes an explicit :class:`numpy.random.Generator`, so a
seeded generator gives a reproducible sequence of choices.
"""

from __future__ import annotations

import logging
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, NoReturn, Protocol

import numpy as np
import numpy.typing as npt

from app.config import LearningConfig, PaperStrategyConfig

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Posterior draws used by ``prob_best`` (Monte Carlo sd at most 0.5/sqrt(4000) ~ 0.008).
PROB_BEST_DRAWS = 4000

#: Relative slack for ``0 <= wins <= votes`` (weighted sums pick up rounding error) and for
#: deciding that two fitness values tie.
_TOLERANCE = 1e-9


class Strategy(Protocol):
    """What the runtime needs of a learning strategy (all methods are pure given ``rng``)."""

    @property
    def name(self) -> str:
        """The registry name (``"thompson"``, ``"paper"``, ``"uniform"``)."""
        ...

    def choose_pair(
        self, wins: npt.ArrayLike, votes: npt.ArrayLike, rng: np.random.Generator
    ) -> tuple[int, int]:
        """Two DIFFERENT behaviour indices to show, first then second."""
        ...

    def best(self, wins: npt.ArrayLike, votes: npt.ArrayLike) -> int | None:
        """The behaviour this strategy would name best (None when there are no votes at all)."""
        ...

    def prob_best(
        self,
        wins: npt.ArrayLike,
        votes: npt.ArrayLike,
        behavior: int,
        rng: np.random.Generator,
    ) -> float:
        """Posterior probability that ``behavior`` is the best one."""
        ...


# --------------------------------------------------------------------------------------------
# Shared helpers


def check_counts(wins: npt.ArrayLike, votes: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Validate a node's statistics and return them as float arrays.

    Both must be 1-D, of the same length >= 2 (a duel needs two behaviours), finite, with
    ``0 <= wins <= votes``. Weighted sums carry rounding error, so values within a relative
    1e-9 outside the bounds are accepted and clipped onto them.
    """
    w = np.asarray(wins, dtype=np.float64)
    v = np.asarray(votes, dtype=np.float64)
    if w.ndim != 1 or v.ndim != 1:
        raise ValueError(f"wins and votes must be 1-D arrays, got shapes {w.shape} and {v.shape}")
    if w.shape != v.shape:
        raise ValueError(f"wins and votes differ in length: {w.size} vs {v.size}")
    if w.size < 2:
        raise ValueError(f"a duel needs at least 2 behaviours, got {w.size}")
    if not (np.isfinite(w).all() and np.isfinite(v).all()):
        raise ValueError(f"wins and votes must be finite, got wins={w.tolist()} votes={v.tolist()}")
    slack = _TOLERANCE * max(1.0, float(np.abs(v).max()))
    if min(float(w.min()), float(v.min())) < -slack or float((w - v).max()) > slack:
        _explain_bad_counts(w, v, slack)
    v = np.clip(v, 0.0, None)
    return np.clip(w, 0.0, v), v


def _explain_bad_counts(w: FloatArray, v: FloatArray, slack: float) -> NoReturn:
    if np.any(v < -slack):
        raise ValueError(f"votes must be >= 0, got {v.tolist()}")
    if np.any(w < -slack):
        raise ValueError(f"wins must be >= 0, got {w.tolist()}")
    bad = int(np.argmax(w - v))
    raise ValueError(
        f"wins cannot exceed votes: behaviour {bad} has wins={float(w[bad])!r} > "
        f"votes={float(v[bad])!r}"
    )


def fitness(wins: npt.ArrayLike, votes: npt.ArrayLike) -> FloatArray:
    """The paper's behaviour rating: positive votes / votes taken part in (NaN when unvoted)."""
    return _fitness(*check_counts(wins, votes))


def _fitness(w: FloatArray, v: FloatArray) -> FloatArray:
    out = np.full(w.shape, np.nan)
    voted = v > 0
    out[voted] = w[voted] / v[voted]
    return out


def _leaders(fit: FloatArray, among: npt.NDArray[np.bool_]) -> npt.NDArray[np.intp]:
    """Indices (ascending) whose fitness ties the maximum over ``among`` (empty if none)."""
    candidates = among & ~np.isnan(fit)
    if not np.any(candidates):
        return np.empty(0, dtype=np.intp)
    top = float(np.max(fit[candidates]))
    return np.flatnonzero(candidates & (fit >= top - _TOLERANCE))


#: A rule naming a node's best behaviour from its statistics: a :meth:`Strategy.best`, or
#: :func:`empirical_best`. Everything that names a best behaviour (the robot's validation
#: performance, ``affecta map``, Figure 4, a report's validation picks) takes one, so that
#: what a report names is what the robot performs.
BestRule = Callable[[npt.ArrayLike, npt.ArrayLike], int | None]


def empirical_best(wins: npt.ArrayLike, votes: npt.ArrayLike) -> int | None:
    """The behaviour with the highest fitness among those with votes.

    Ties go to the behaviour that took part in more votes (1/1 and 3/3 both have fitness 1.0;
    the second is better evidence), then to the lowest index, so a report is deterministic;
    the paper strategy's *choices* break ties at random instead (see :class:`PaperStrategy`).
    Behaviours with no votes have no fitness and cannot be named best; with no votes at all
    the answer is None. The same rule names a room's best in :mod:`app.run_summary`.
    """
    w, v = check_counts(wins, votes)
    leaders = _leaders(_fitness(w, v), v > 0)
    if not leaders.size:
        return None
    most = float(np.max(v[leaders]))
    return int(leaders[v[leaders] >= most - _TOLERANCE * max(1.0, most)][0])


def _check_behavior(behavior: int, n: int) -> int:
    try:
        index = operator.index(behavior)
    except TypeError:
        raise ValueError(f"behavior must be an integer index, got {behavior!r}") from None
    if not 0 <= index < n:
        raise ValueError(f"behavior must be in 0..{n - 1}, got {index}")
    return index


def _check_prior(prior: tuple[float, float]) -> None:
    if len(prior) != 2:
        raise ValueError(f"prior must be (alpha, beta), got {prior!r}")
    alpha, beta = prior
    if not (math.isfinite(alpha) and math.isfinite(beta) and alpha > 0 and beta > 0):
        raise ValueError(f"prior (alpha, beta) must both be finite and > 0, got {prior!r}")


def _check_draws(draws: int) -> None:
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws!r}")


def beta_posterior(
    wins: npt.ArrayLike, votes: npt.ArrayLike, prior: tuple[float, float] = (1.0, 1.0)
) -> tuple[FloatArray, FloatArray]:
    """Beta(alpha + wins, beta + votes - wins) parameters per behaviour."""
    _check_prior(prior)
    w, v = check_counts(wins, votes)
    return prior[0] + w, prior[1] + (v - w)


def posterior_prob_best(
    wins: npt.ArrayLike,
    votes: npt.ArrayLike,
    behavior: int,
    rng: np.random.Generator,
    prior: tuple[float, float] = (1.0, 1.0),
    draws: int = PROB_BEST_DRAWS,
) -> float:
    """Monte Carlo P(``behavior`` has the highest win probability) under the Beta posterior.

    Draws ``draws`` joint samples of all behaviours' win probabilities (vectorised) and counts
    how often ``behavior`` is the largest. With no votes and a symmetric prior this is about
    1/n_behaviors; for a behaviour that dominates over many votes it approaches 1.
    """
    _check_draws(draws)
    a, b = beta_posterior(wins, votes, prior)
    index = _check_behavior(behavior, a.size)
    samples = rng.beta(a, b, size=(draws, a.size))
    return float(np.mean(np.argmax(samples, axis=1) == index))


def _random_pair(n: int, rng: np.random.Generator) -> tuple[int, int]:
    first, second = rng.choice(n, size=2, replace=False)
    return int(first), int(second)


# --------------------------------------------------------------------------------------------
# The paper's epsilon-greedy


class _PosteriorProbBest:
    """What every strategy shares: the checked ``prior``/``draws`` fields and ``prob_best``,
    a Monte Carlo estimate over the Beta(``prior``) posterior of the counts, whatever the
    strategy chooses with."""

    prior: tuple[float, float]
    draws: int

    def __post_init__(self) -> None:
        _check_prior(self.prior)
        _check_draws(self.draws)

    def prob_best(
        self,
        wins: npt.ArrayLike,
        votes: npt.ArrayLike,
        behavior: int,
        rng: np.random.Generator,
    ) -> float:
        return posterior_prob_best(wins, votes, behavior, rng, self.prior, self.draws)


@dataclass(frozen=True)
class PaperChoice:
    """A pair chosen by the paper strategy, with the branch that chose it (for the log)."""

    first: int
    second: int
    mode: Literal["explore", "verify"]

    @property
    def pair(self) -> tuple[int, int]:
        return self.first, self.second


@dataclass(frozen=True)
class PaperStrategy(_PosteriorProbBest):
    """The paper's epsilon-greedy explore/verify schedule.

    What the paper says: "a classic epsilon greedy reinforcement approach with an exploration
    part and a verification part (in a 4/1 ratio decreasing over time). The exploration path
    used a random behavior while the verification strategy would use and test the currently
    rated best-fitted behavior." Everything beyond that is our reading:

    * **Explore share.** "4/1 decreasing over time" is read as the probability of exploring
      starting at ``explore_start`` (0.8 = 4:1) and decaying exponentially towards
      ``explore_end``: ``end + (start - end) * 0.5 ** (n / half_life_votes)``, where ``n`` is
      the node's duel count ``votes.sum() / 2`` (each duel adds one vote to each of two
      behaviours; ``half_life_votes`` is counted in these duels). "Over time" is read per
      context, not per robot lifetime, so that a new room is explored more eagerly than a
      familiar one. It is not explored as eagerly as the first room was: the map spreads
      every vote over the grid with weight ``0.5 ** steps`` (no radius by default; the paper
      gives none), so a new room's node already holds a share of the earlier room's duels
      (in the experiment, several weighted duels at the small room's first node, an explore
      share of about 0.6 rather than 0.8). A ``[map] radius`` keeps far rooms apart. The end
      value and half-life are ours; the paper gives neither.
    * **Explore** shows two uniformly random different behaviours (the paper says "a random
      behavior"; a duel needs two).
    * **Verify** shows the current empirical best against a partner: a uniformly random other
      behaviour (``verify_partner="random"``), or the runner-up, the best of the others
      (``"runner_up"``). Which of the two is shown first is a fair coin, so the best is not
      always seen first (order effects would bias the votes).
    * **Empirical best** = highest ``wins / votes`` among behaviours with votes. Ties are
      broken uniformly at random when choosing, so no behaviour is favoured by its index
      before the votes separate them; :meth:`best` is :func:`empirical_best` (ties: more
      votes, then the lowest index) so that a report is deterministic.
    * **Unvoted behaviours** have no fitness: they are never the empirical best nor the
      runner-up (they are reached through exploration and as random verify partners). If no
      behaviour has votes yet, a verify draw has nothing to verify and falls back to explore;
      if no other behaviour has votes, the runner-up falls back to a random other.

    :meth:`prob_best` is not part of the paper: it uses the Beta(``prior``) posterior on the
    same counts, like :class:`ThompsonStrategy`, so reports can compare strategies.
    """

    config: PaperStrategyConfig = field(default_factory=PaperStrategyConfig)
    prior: tuple[float, float] = (1.0, 1.0)
    draws: int = PROB_BEST_DRAWS
    name: str = field(default="paper", init=False)

    def __post_init__(self) -> None:
        cfg = self.config
        if not (0 <= cfg.explore_start <= 1 and 0 <= cfg.explore_end <= 1):
            raise ValueError(
                f"explore_start and explore_end must be in [0, 1], got "
                f"{cfg.explore_start!r} and {cfg.explore_end!r}"
            )
        if not cfg.half_life_votes > 0:
            raise ValueError(f"half_life_votes must be > 0, got {cfg.half_life_votes!r}")
        if cfg.verify_partner not in ("random", "runner_up"):
            raise ValueError(
                f"verify_partner must be 'random' or 'runner_up', got {cfg.verify_partner!r}"
            )
        super().__post_init__()

    def explore_probability(self, n_duels: float) -> float:
        """Probability of exploring at a node that has seen ``n_duels`` duels."""
        if not (math.isfinite(n_duels) and n_duels >= 0):
            raise ValueError(f"n_duels must be finite and >= 0, got {n_duels!r}")
        cfg = self.config
        decay = 0.5 ** (n_duels / cfg.half_life_votes)
        return cfg.explore_end + (cfg.explore_start - cfg.explore_end) * decay

    def choose(
        self, wins: npt.ArrayLike, votes: npt.ArrayLike, rng: np.random.Generator
    ) -> PaperChoice:
        """Pick a pair and say whether it came from the explore or the verify branch."""
        w, v = check_counts(wins, votes)
        n = w.size
        explore = rng.random() < self.explore_probability(float(v.sum()) / 2.0)
        fit = _fitness(w, v)
        leaders = _leaders(fit, v > 0)
        if explore or leaders.size == 0:
            first, second = _random_pair(n, rng)
            return PaperChoice(first, second, "explore")
        best = int(leaders[rng.integers(leaders.size)])
        others = np.arange(n) != best
        if self.config.verify_partner == "runner_up":
            runners = _leaders(fit, others & (v > 0))
            pool = runners if runners.size else np.flatnonzero(others)
        else:
            pool = np.flatnonzero(others)
        partner = int(pool[rng.integers(pool.size)])
        if rng.random() < 0.5:
            return PaperChoice(best, partner, "verify")
        return PaperChoice(partner, best, "verify")

    def choose_pair(
        self, wins: npt.ArrayLike, votes: npt.ArrayLike, rng: np.random.Generator
    ) -> tuple[int, int]:
        return self.choose(wins, votes, rng).pair

    def best(self, wins: npt.ArrayLike, votes: npt.ArrayLike) -> int | None:
        return empirical_best(wins, votes)


# --------------------------------------------------------------------------------------------
# Thompson sampling


@dataclass(frozen=True)
class ThompsonStrategy(_PosteriorProbBest):
    """Beta-Bernoulli Thompson sampling on the wins/votes statistic, for a duel.

    Behaviour ``b``'s chance of being voted the better fit is given a Beta(alpha, beta) prior;
    after ``wins[b]`` positive votes out of ``votes[b]`` the posterior is
    Beta(alpha + wins, beta + votes - wins). (Treating each vote as an independent Bernoulli
    trial of ``b`` ignores who it was against: the same simplification as the paper's
    fitness, and what keeps the statistic one number per behaviour.)

    The first candidate is the argmax of one posterior draw; the second is the best *other*
    behaviour under a second, independent draw. So the pair is always two different
    behaviours, the likely best is shown often, and its challengers are sampled in
    proportion to their chance of being better. :meth:`best` names the highest posterior
    mean (ties -> lowest index), None when there are no votes at all.
    """

    prior: tuple[float, float] = (1.0, 1.0)
    draws: int = PROB_BEST_DRAWS
    name: str = field(default="thompson", init=False)

    def choose_pair(
        self, wins: npt.ArrayLike, votes: npt.ArrayLike, rng: np.random.Generator
    ) -> tuple[int, int]:
        a, b = beta_posterior(wins, votes, self.prior)
        first = int(np.argmax(rng.beta(a, b)))
        second_draw = rng.beta(a, b)
        second_draw[first] = -np.inf
        return first, int(np.argmax(second_draw))

    def best(self, wins: npt.ArrayLike, votes: npt.ArrayLike) -> int | None:
        w, v = check_counts(wins, votes)
        if not np.any(v > 0):
            return None
        a, b = beta_posterior(w, v, self.prior)
        mean = a / (a + b)
        return int(np.flatnonzero(mean >= float(np.max(mean)) - _TOLERANCE)[0])


# --------------------------------------------------------------------------------------------
# Uniform (data collection)


@dataclass(frozen=True)
class UniformStrategy(_PosteriorProbBest):
    """A uniformly random pair of different behaviours: no learning in the choice.

    For collecting unbiased vote data (every pair equally often in expectation). :meth:`best`
    is the empirical best (as :func:`empirical_best`); :meth:`prob_best` uses the
    Beta(``prior``) posterior on the same counts.
    """

    prior: tuple[float, float] = (1.0, 1.0)
    draws: int = PROB_BEST_DRAWS
    name: str = field(default="uniform", init=False)

    def choose_pair(
        self, wins: npt.ArrayLike, votes: npt.ArrayLike, rng: np.random.Generator
    ) -> tuple[int, int]:
        w, _ = check_counts(wins, votes)
        return _random_pair(w.size, rng)

    def best(self, wins: npt.ArrayLike, votes: npt.ArrayLike) -> int | None:
        return empirical_best(wins, votes)


# --------------------------------------------------------------------------------------------
# Registry

StrategyFactory = Callable[[LearningConfig], Strategy]

#: Strategy name -> factory from the learning config; later code selects by name.
STRATEGIES: dict[str, StrategyFactory] = {
    "thompson": lambda config: ThompsonStrategy(prior=config.prior),
    "paper": lambda config: PaperStrategy(config=config.paper, prior=config.prior),
    "uniform": lambda config: UniformStrategy(prior=config.prior),
}


def make_strategy(config: LearningConfig | None = None) -> Strategy:
    """The strategy the config names (defaults: Thompson with a Beta(1, 1) prior)."""
    config = config if config is not None else LearningConfig()
    factory = STRATEGIES.get(config.strategy)
    if factory is None:
        known = ", ".join(sorted(STRATEGIES))
        raise ValueError(f"unknown learning strategy {config.strategy!r} (known: {known})")
    strategy = factory(config)
    log.debug("learning strategy: %s", strategy)
    return strategy
