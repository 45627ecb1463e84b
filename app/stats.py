"""The statistics the paper reports, and the intervals later reports need, without scipy.

* :func:`binomial_test` -- exact binomial test (the paper's validation: 58 of 90 observers
  preferred the robot's pick; exact one-sided p = 0.004023).
* :func:`binomial_test_normal` -- the normal approximation with continuity correction, which
  is what gives the paper's printed p = .004204.
* :func:`vote_distribution_test` -- do two rooms' votes differ (the paper: p < .05)?
* :func:`wilson_interval`, :func:`mean_ci` -- intervals for a rate and for a mean.

The special functions (regularized incomplete gamma and beta, for the chi-square and Student
t distributions) follow the series / continued-fraction evaluations of Numerical Recipes
(Press et al., 3rd ed., sections 6.2 and 6.4). Only the standard library and numpy are used,
so the robot needs no scipy.
"""

from __future__ import annotations

import logging
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Literal

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

Alternative = Literal["greater", "less", "two-sided"]
ALTERNATIVES: tuple[str, ...] = ("greater", "less", "two-sided")

_EPS = 1e-15
_TINY = 1e-300
_MAX_ITERATIONS = 10_000
#: scipy.stats.binomtest's relative slack when collecting "as or less likely" outcomes.
_TWO_SIDED_SLACK = 1 + 1e-7


# --------------------------------------------------------------------------------------------
# Argument checks


def _count(name: str, value: int) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer count, got {value!r}")
    try:
        count = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer count, got {value!r}") from None
    if count < 0:
        raise ValueError(f"{name} must be >= 0, got {count}")
    return count


def _check_kn(k: int, n: int) -> tuple[int, int]:
    k, n = _count("k", k), _count("n", n)
    if k > n:
        raise ValueError(f"k must not exceed n, got k={k} > n={n}")
    return k, n


def _check_p(p: float) -> float:
    p = float(p)
    if not (math.isfinite(p) and 0 < p < 1):
        raise ValueError(f"p must be strictly between 0 and 1, got {p!r}")
    return p


def _check_alternative(alternative: str) -> None:
    if alternative not in ALTERNATIVES:
        raise ValueError(
            f"alternative must be one of {', '.join(ALTERNATIVES)}; got {alternative!r}"
        )


def _check_confidence(confidence: float) -> float:
    confidence = float(confidence)
    if not (math.isfinite(confidence) and 0 < confidence < 1):
        raise ValueError(f"confidence must be strictly between 0 and 1, got {confidence!r}")
    return confidence


# --------------------------------------------------------------------------------------------
# Binomial tests


#: Largest N the exact binomial test is run for by the commands (about a second and 8 MB of
#: weights; 10**11 of them would be a MemoryError).
BINOMIAL_MAX_N = 1_000_000


def _binomial_log_weights(n: int, p: float) -> list[float]:
    """log(P(X = i) / P(X = mode)) for i = 0..n, X ~ Binomial(n, p).

    Built outwards from the mode with the ratio P(i+1)/P(i) = (n-i)/(i+1) * p/(1-p), so no
    huge log-gamma values cancel (lgamma(10001) ~ 8e4 would cost ~1e-11 relative error).
    Dividing by the sum of all weights then gives probabilities accurate to ~1e-13.
    """
    mode = min(n, math.floor((n + 1) * p))
    log_odds = math.log(p) - math.log1p(-p)
    logs = [0.0] * (n + 1)
    for i in range(mode, n):
        logs[i + 1] = logs[i] + math.log((n - i) / (i + 1)) + log_odds
    for i in range(mode, 0, -1):
        logs[i - 1] = logs[i] + math.log(i / (n - i + 1)) - log_odds
    return logs


def _log_sum_exp(logs: Sequence[float]) -> float:
    """log(sum(exp(x))) computed around the largest term, so tiny tails do not vanish early
    (and a sum below the smallest float still has a logarithm)."""
    if not logs:
        return -math.inf
    top = max(logs)
    return top + math.log(math.fsum(math.exp(x - top) for x in logs))


def binomial_test_log(
    k: int, n: int, p: float = 0.5, alternative: Alternative = "greater"
) -> float:
    """The natural logarithm of :func:`binomial_test`'s p-value.

    For counts so lopsided that the p-value is below the smallest float (1,000,000 of
    1,000,000 gives 2**-1,000,000), this is still finite, so a caller can say how small.
    """
    k, n = _check_kn(k, n)
    p = _check_p(p)
    _check_alternative(alternative)
    logs = _binomial_log_weights(n, p)
    if alternative == "greater":
        tail = _log_sum_exp(logs[k:])
    elif alternative == "less":
        tail = _log_sum_exp(logs[: k + 1])
    else:
        threshold = logs[k] + math.log(_TWO_SIDED_SLACK)
        tail = _log_sum_exp([x for x in logs if x <= threshold])
    return min(0.0, tail - _log_sum_exp(logs))


def binomial_test(k: int, n: int, p: float = 0.5, alternative: Alternative = "greater") -> float:
    """Exact binomial test p-value for ``k`` successes in ``n`` trials under success rate ``p``.

    * ``"greater"``: P(X >= k) -- the paper's one-tailed test (58 of 90 -> 0.004023);
    * ``"less"``: P(X <= k);
    * ``"two-sided"``: the total probability of all outcomes no more likely than ``k`` (the
      "method of small p-values", as scipy.stats.binomtest, with its 1e-7 relative slack).

    Each tail is summed directly (never as ``1 - other tail``), from probabilities built in
    log space outwards from the mode, so p-values far below machine epsilon keep their
    relative accuracy (~1e-12) and ``n`` in the tens of thousands is fast (milliseconds).
    Below the smallest float the p-value is 0.0: :func:`binomial_test_log` still tells.
    """
    return math.exp(binomial_test_log(k, n, p, alternative))


def _normal_sf(z: float) -> float:
    """P(Z > z) for a standard normal Z, accurate in the far tail (erfc, not 1 - cdf)."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def binomial_test_normal(
    k: int, n: int, p: float = 0.5, alternative: Alternative = "greater"
) -> float:
    """Normal approximation to :func:`binomial_test`, with continuity correction.

    X ~ Binomial(n, p) is approximated by N(np, np(1-p)); "greater" is P(X >= k) ~
    P(Z > (k - 0.5 - np) / sd), "less" is P(X <= k) ~ P(Z < (k + 0.5 - np) / sd), and
    "two-sided" is 2 P(Z > (|k - np| - 0.5) / sd), capped at 1. For 58 of 90 this gives the
    paper's .004204 (the exact value is .004023). Needs n >= 1.
    """
    k, n = _check_kn(k, n)
    p = _check_p(p)
    _check_alternative(alternative)
    if n == 0:
        raise ValueError("the normal approximation needs n >= 1")
    mean = n * p
    sd = math.sqrt(n * p * (1 - p))
    if alternative == "greater":
        value = 1.0 if k == 0 else _normal_sf((k - 0.5 - mean) / sd)
    elif alternative == "less":
        value = 1.0 if k == n else _normal_sf((mean - k - 0.5) / sd)
    else:
        distance = abs(k - mean) - 0.5
        value = 1.0 if distance <= 0 else 2.0 * _normal_sf(distance / sd)
    return min(1.0, value)


# --------------------------------------------------------------------------------------------
# Special functions: regularized incomplete gamma and beta


def _log_gamma_prefactor(a: float, x: float) -> float:
    return -x + a * math.log(x) - math.lgamma(a)


def _gamma_p_series(a: float, x: float) -> float:
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_ITERATIONS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            return total * math.exp(_log_gamma_prefactor(a, x))
    raise ArithmeticError(f"incomplete gamma series did not converge for a={a}, x={x}")


def _gamma_q_continued_fraction(a: float, x: float) -> float:
    # Modified Lentz evaluation of the continued fraction for Q(a, x) (NR 6.2.7).
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_ITERATIONS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        if abs(d) < _TINY:
            d = _TINY
        c = b + an / c
        if abs(c) < _TINY:
            c = _TINY
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            return h * math.exp(_log_gamma_prefactor(a, x))
    raise ArithmeticError(f"incomplete gamma fraction did not converge for a={a}, x={x}")


def regularized_gamma_q(a: float, x: float) -> float:
    """Q(a, x) = Gamma(a, x) / Gamma(a), the regularized upper incomplete gamma function."""
    if not (math.isfinite(a) and a > 0):
        raise ValueError(f"a must be finite and > 0, got {a!r}")
    if math.isnan(x) or x < 0:
        raise ValueError(f"x must be >= 0, got {x!r}")
    if x == 0:
        return 1.0
    if math.isinf(x):
        return 0.0
    if x < a + 1.0:
        return max(0.0, 1.0 - _gamma_p_series(a, x))
    return min(1.0, _gamma_q_continued_fraction(a, x))


def chi2_sf(x: float, dof: float) -> float:
    """P(X > x) for X chi-square with ``dof`` degrees of freedom (e.g. sf(3.841, 1) ~ 0.05)."""
    if not (math.isfinite(dof) and dof > 0):
        raise ValueError(f"dof must be finite and > 0, got {dof!r}")
    if math.isnan(x):
        raise ValueError("x must not be NaN")
    if x <= 0:
        return 1.0
    return regularized_gamma_q(dof / 2.0, x / 2.0)


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    # Modified Lentz evaluation of the continued fraction for I_x(a, b) (NR 6.4.5).
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c = 1.0
    d = 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) >= _TINY else _TINY)
    h = d
    for m in range(1, _MAX_ITERATIONS):
        m2 = 2 * m
        for aa in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) >= _TINY else _TINY)
            c = 1.0 + aa / c
            if abs(c) < _TINY:
                c = _TINY
            delta = d * c
            h *= delta
        if abs(delta - 1.0) < _EPS:
            return h
    raise ArithmeticError(f"incomplete beta fraction did not converge for a={a}, b={b}, x={x}")


def regularized_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b), the regularized incomplete beta function, for a, b > 0 and 0 <= x <= 1."""
    if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"a and b must be finite and > 0, got a={a!r}, b={b!r}")
    if not 0 <= x <= 1:
        raise ValueError(f"x must be in [0, 1], got {x!r}")
    if x == 0 or x == 1:
        return float(x)
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def t_sf(t: float, dof: float) -> float:
    """P(T > t) for Student's t with ``dof`` degrees of freedom."""
    if not (math.isfinite(dof) and dof > 0):
        raise ValueError(f"dof must be finite and > 0, got {dof!r}")
    tail = 0.5 * regularized_beta(dof / 2.0, 0.5, dof / (dof + t * t))
    return tail if t >= 0 else 1.0 - tail


def t_ppf(q: float, dof: float) -> float:
    """The ``q`` quantile of Student's t (inverse of the cdf), by bisection on :func:`t_sf`."""
    if not (math.isfinite(q) and 0 < q < 1):
        raise ValueError(f"q must be strictly between 0 and 1, got {q!r}")
    if q < 0.5:
        return -t_ppf(1.0 - q, dof)
    if q == 0.5:
        return 0.0
    target = 1.0 - q
    high = 1.0
    while t_sf(high, dof) > target:
        high *= 2.0
    low = 0.0
    for _ in range(200):
        mid = 0.5 * (low + high)
        if t_sf(mid, dof) > target:
            low = mid
        else:
            high = mid
        if high - low <= 1e-12 * high:
            break
    return 0.5 * (low + high)


# --------------------------------------------------------------------------------------------
# Do two rooms' votes differ?


@dataclass(frozen=True)
class TestResult:
    """The outcome of a hypothesis test.

    ``method`` is ``"chi2"`` (asymptotic chi-square p-value) or ``"permutation"`` (Monte
    Carlo p-value (hits + 1) / (resamples + 1), which is never 0 and is exact in the sense
    of never being anti-conservative). ``kind`` names the hypothesis (see
    :func:`vote_distribution_test`). ``resamples`` is 0 for chi-square.
    """

    __test__ = False  # not a pytest test class, despite the name

    statistic: float
    dof: int
    p_value: float
    method: str
    kind: str
    resamples: int = 0


VoteKind = Literal["winners", "win_rates"]
VoteMethod = Literal["auto", "chi2", "permutation"]


def _vote_counts(name: str, values: npt.ArrayLike) -> npt.NDArray[np.int64]:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of counts, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    if np.any(array < 0):
        raise ValueError(f"{name} must be >= 0, got {array.tolist()}")
    if np.any(array != np.round(array)):
        raise ValueError(
            f"{name} must be whole vote counts (from the vote log, not neighbourhood-weighted "
            f"map statistics), got {array.tolist()}"
        )
    return array.astype(np.int64)


def _pearson(table: npt.NDArray[np.float64]) -> float:
    """Pearson's chi-square statistic of homogeneity for a 2-D table (zero margins dropped)."""
    table = table[table.sum(axis=1) > 0][:, table.sum(axis=0) > 0]
    if table.size == 0:
        return 0.0
    expected = np.outer(table.sum(axis=1), table.sum(axis=0)) / table.sum()
    return float(np.sum((table - expected) ** 2 / expected))


def _pearson_rows(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Pearson's statistic of the 2 x k tables with rows ``a[r]`` and ``b[r]``, for each r."""
    total = a + b
    n_a = a.sum(axis=-1, keepdims=True)
    n_b = b.sum(axis=-1, keepdims=True)
    grand = n_a + n_b
    with np.errstate(divide="ignore", invalid="ignore"):
        exp_a = total * n_a / grand
        exp_b = total * n_b / grand
        terms = np.where(exp_a > 0, (a - exp_a) ** 2 / exp_a, 0.0)
        terms = terms + np.where(exp_b > 0, (b - exp_b) ** 2 / exp_b, 0.0)
    return np.asarray(terms.sum(axis=-1), dtype=np.float64)


def vote_distribution_test(
    wins_a: npt.ArrayLike,
    votes_a: npt.ArrayLike,
    wins_b: npt.ArrayLike,
    votes_b: npt.ArrayLike,
    *,
    kind: VoteKind = "winners",
    method: VoteMethod = "auto",
    resamples: int = 9999,
    rng: np.random.Generator | int = 0,
) -> TestResult:
    """Test whether two rooms' votes differ, from per-behaviour win and vote counts.

    The paper reports "a significant (p < .05) difference in the distribution of votes for
    the two physical contexts" without naming the test. Two readings are offered:

    ``kind="winners"`` (default, our reading of the paper)
        Chi-square test of homogeneity of the 2 x k table of *positive votes per behaviour*
        in each room: does the distribution of winners differ between the rooms? Each duel
        has one winner, so the table's cells are independent duels. Caveat: if the robot
        shows behaviours adaptively, how often each could win is shaped by the schedule, so
        a difference can reflect the schedule as well as the people; the test is cleanest on
        votes collected with the ``uniform`` (or the paper's mostly random) strategy.
    ``kind="win_rates"``
        For each behaviour with votes in both rooms, the 2 x 2 table room x (won, lost); the
        statistic is the sum of their Pearson statistics, with one degree of freedom per
        table. This asks whether a behaviour, *when shown*, is preferred equally often in both
        rooms, so it conditions on how often each was shown (a behaviour's wins and losses
        are not independent across behaviours: a duel adds a win to one and a loss to
        another, so treat this as approximate).

    ``method``: ``"chi2"`` uses the asymptotic chi-square distribution; ``"permutation"`` a
    Monte Carlo conditional test that keeps the table's margins (room totals and per-behaviour
    totals) and reshuffles which room each vote came from, with p = (hits + 1) /
    (resamples + 1); ``"auto"`` uses chi-square when every expected count is at least 5
    (Cochran's rule) and the permutation test otherwise. The permutation test is
    reproducible: ``rng`` is a seed (default 0) or a Generator.

    Counts must be whole numbers from the vote log: neighbourhood-weighted map statistics
    are not counts of independent votes, and a test on them would be overconfident.
    Behaviours (columns) with no data in either room are dropped; with nothing left to
    compare (dof 0) the result is statistic 0, p = 1.
    """
    wa, va = _vote_counts("wins_a", wins_a), _vote_counts("votes_a", votes_a)
    wb, vb = _vote_counts("wins_b", wins_b), _vote_counts("votes_b", votes_b)
    if not (wa.shape == va.shape == wb.shape == vb.shape):
        raise ValueError(
            "wins_a, votes_a, wins_b and votes_b must have the same length, got "
            f"{wa.size}, {va.size}, {wb.size}, {vb.size}"
        )
    if wa.size < 2:
        raise ValueError(f"need at least 2 behaviours to compare, got {wa.size}")
    for name, w, v in (("room a", wa, va), ("room b", wb, vb)):
        if np.any(w > v):
            bad = int(np.argmax(w - v))
            raise ValueError(
                f"{name}: behaviour {bad} has more wins ({w[bad]}) than votes ({v[bad]})"
            )
        if v.sum() == 0:
            raise ValueError(f"{name} has no votes")
    if kind not in ("winners", "win_rates"):
        raise ValueError(f"kind must be 'winners' or 'win_rates', got {kind!r}")
    if method not in ("auto", "chi2", "permutation"):
        raise ValueError(f"method must be 'auto', 'chi2' or 'permutation', got {method!r}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples!r}")
    generator = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if kind == "winners":
        return _winners_test(wa, wb, method, resamples, generator)
    return _win_rates_test(wa, va, wb, vb, method, resamples, generator)


def _permutation_p(observed: float, simulated: npt.NDArray[np.float64]) -> float:
    hits = int(np.count_nonzero(simulated >= observed - 1e-9 * max(1.0, observed)))
    return (hits + 1) / (simulated.size + 1)


def _winners_test(
    wa: npt.NDArray[np.int64],
    wb: npt.NDArray[np.int64],
    method: str,
    resamples: int,
    rng: np.random.Generator,
) -> TestResult:
    keep = (wa + wb) > 0
    a, b = wa[keep].astype(np.float64), wb[keep].astype(np.float64)
    if a.sum() == 0 or b.sum() == 0:
        raise ValueError("kind='winners' needs at least one positive vote in each room")
    dof = int(keep.sum()) - 1
    if dof == 0:
        return TestResult(0.0, 0, 1.0, "chi2", "winners")
    table = np.vstack([a, b])
    statistic = _pearson(table)
    expected = np.outer(table.sum(axis=1), table.sum(axis=0)) / table.sum()
    if method == "chi2" or (method == "auto" and float(expected.min()) >= 5):
        return TestResult(statistic, dof, chi2_sf(statistic, dof), "chi2", "winners")
    # Keep each behaviour's total wins and each room's total: room a's winners are a draw
    # without replacement from the pooled winners.
    pooled = (a + b).astype(np.int64)
    draws = rng.multivariate_hypergeometric(pooled, int(a.sum()), size=resamples)
    sim_a = draws.astype(np.float64)
    simulated = _pearson_rows(sim_a, (a + b) - sim_a)
    p_value = _permutation_p(statistic, simulated)
    return TestResult(statistic, dof, p_value, "permutation", "winners", resamples)


def _win_rates_test(
    wa: npt.NDArray[np.int64],
    va: npt.NDArray[np.int64],
    wb: npt.NDArray[np.int64],
    vb: npt.NDArray[np.int64],
    method: str,
    resamples: int,
    rng: np.random.Generator,
) -> TestResult:
    wins, losses = wa + wb, (va - wa) + (vb - wb)
    # A behaviour's 2x2 table says something only if it was shown in both rooms and has
    # both wins and losses overall.
    keep = (va > 0) & (vb > 0) & (wins > 0) & (losses > 0)
    dof = int(keep.sum())
    if dof == 0:
        return TestResult(0.0, 0, 1.0, "chi2", "win_rates")
    wa_k, va_k, wb_k, vb_k = (x[keep].astype(np.float64) for x in (wa, va, wb, vb))
    # One 2x2 table per behaviour, as rows of (won, lost) for room a and room b.
    rows_a = np.stack([wa_k, va_k - wa_k], axis=-1)
    rows_b = np.stack([wb_k, vb_k - wb_k], axis=-1)
    statistic = float(_pearson_rows(rows_a, rows_b).sum())
    totals = rows_a + rows_b
    grand = (va_k + vb_k)[:, None]
    expected = np.concatenate([totals * va_k[:, None] / grand, totals * vb_k[:, None] / grand])
    if method == "chi2" or (method == "auto" and float(expected.min()) >= 5):
        return TestResult(statistic, dof, chi2_sf(statistic, dof), "chi2", "win_rates")
    # Per behaviour, keep its votes in each room and its total wins: room a's wins are
    # hypergeometric. Behaviours are resampled independently.
    won = (wa_k + wb_k).astype(np.int64)
    lost = (va_k + vb_k - wa_k - wb_k).astype(np.int64)
    draws = rng.hypergeometric(won, lost, va_k.astype(np.int64), size=(resamples, dof))
    sim_wa = draws.astype(np.float64)
    sim_wb = won.astype(np.float64) - sim_wa
    sim_rows_a = np.stack([sim_wa, va_k - sim_wa], axis=-1)
    sim_rows_b = np.stack([sim_wb, vb_k - sim_wb], axis=-1)
    simulated = _pearson_rows(sim_rows_a, sim_rows_b).sum(axis=-1)
    p_value = _permutation_p(statistic, simulated)
    return TestResult(statistic, dof, p_value, "permutation", "win_rates", resamples)


# --------------------------------------------------------------------------------------------
# Intervals


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a success rate k/n.

    Chosen over the textbook k/n +- z sd because it stays inside [0, 1] and keeps close to
    its nominal coverage for the small counts a robot collects (a behaviour's 10 votes).
    """
    k, n = _check_kn(k, n)
    confidence = _check_confidence(confidence)
    if n == 0:
        raise ValueError("a rate needs n >= 1 trials")
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    phat = k / n
    denominator = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denominator
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denominator
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def mean_ci(values: npt.ArrayLike, confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the Student t confidence interval for the mean of ``values``.

    mean +- t_{(1+confidence)/2, n-1} * s / sqrt(n), with s the sample standard deviation.
    It assumes the mean is roughly normally distributed (true for sums of many ratings, and
    t widens the interval for few values); it tends to the normal interval as n grows.
    Needs at least 2 finite values.
    """
    confidence = _check_confidence(confidence)
    array = np.asarray(values, dtype=np.float64).ravel()
    if array.size < 2:
        raise ValueError(f"a confidence interval for a mean needs >= 2 values, got {array.size}")
    if not np.all(np.isfinite(array)):
        raise ValueError("values must be finite (no NaN or infinity)")
    mean = float(array.mean())
    sem = float(array.std(ddof=1)) / math.sqrt(array.size)
    half = t_ppf(0.5 + confidence / 2.0, array.size - 1) * sem
    return mean, mean - half, mean + half
