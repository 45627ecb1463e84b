"""``affecta stats binomial K N``: the paper's validation test, exact and as the paper printed it.

The paper reports p = .004204 for 58 of 90 observers; that is the continuity-corrected normal
approximation, while the exact one-tailed binomial p is .004023. This command prints both, so
anyone can check a validation result without scipy.
"""

from __future__ import annotations

import argparse
import math
import sys

from app.cli import UserError
from app.stats import ALTERNATIVES, BINOMIAL_MAX_N, binomial_test_log, binomial_test_normal


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("stats", help="statistical tests used to judge the robot")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    binomial = actions.add_parser(
        "binomial",
        help="binomial test of K successes in N trials (exact and normal approximation)",
        description="Binomial test of K successes out of N trials against success rate P "
        "(e.g. 58 of 90 observers preferring the robot's pick, P = 0.5). Prints the exact "
        "p-value and the continuity-corrected normal approximation the paper reports.",
    )
    binomial.add_argument("k", metavar="K", type=int, help="number of successes")
    binomial.add_argument("n", metavar="N", type=int, help="number of trials")
    binomial.add_argument(
        "--p",
        dest="p0",
        type=float,
        default=0.5,
        metavar="P",
        help="success rate under the null hypothesis, in (0, 1) (default 0.5: chance)",
    )
    binomial.add_argument(
        "--alternative",
        choices=ALTERNATIVES,
        default="greater",
        help="greater: P(X >= K), the paper's one-tailed test (default); less: P(X <= K); "
        "two-sided: outcomes no more likely than K",
    )
    binomial.set_defaults(handler=_binomial)


def _format_p(value: float) -> str:
    """``= value``: six decimals like the paper, scientific notation where six decimals would
    show 0, and ``< smallest float`` where the value underflowed to 0."""
    if value == 0.0:
        return f"< {sys.float_info.min:.1e} (below the smallest float)"
    return f"= {value:.6f}" if value >= 1e-4 else f"= {value:.3e}"


def _format_log_p(log_p: float) -> str:
    """A p-value given by its natural logarithm, in the same notation as :func:`_format_p`,
    also where the value itself is below the smallest float (it would print as 0)."""
    if log_p > -700:  # exp() of this is a normal float
        return _format_p(math.exp(log_p))
    exponent = math.floor(log_p / math.log(10))
    mantissa = 10 ** (log_p / math.log(10) - exponent)
    if mantissa >= 9.9995:  # rounds up to 10.000
        mantissa, exponent = mantissa / 10, exponent + 1
    return f"= {mantissa:.3f}e{exponent:+d}"


def _binomial(args: argparse.Namespace) -> int:
    k, n, p0 = args.k, args.n, args.p0
    if n < 1:
        raise UserError(f"stats binomial: N must be at least 1, got {n}")
    if n > BINOMIAL_MAX_N:  # the exact test holds N+1 weights
        raise UserError(f"stats binomial: N must be at most {BINOMIAL_MAX_N:,}, got {n:,}")
    if k < 0:
        raise UserError(f"stats binomial: K must be >= 0, got {k}")
    if k > n:
        raise UserError(f"stats binomial: K must not exceed N, got K={k} > N={n}")
    if not 0 < p0 < 1:
        raise UserError(f"stats binomial: --p must be strictly between 0 and 1, got {p0}")
    exact_log = binomial_test_log(k, n, p0, args.alternative)
    normal = binomial_test_normal(k, n, p0, args.alternative)
    print(f"k={k} n={n} p0={p0!r} alternative={args.alternative}")  # (:g said 1 for .9999999)
    print(f"exact binomial p {_format_log_p(exact_log)}")
    print(f"normal approximation (continuity corrected) p {_format_p(normal)}")
    return 0
