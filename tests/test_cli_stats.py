"""Tests for ``affecta stats binomial`` through the real CLI entry point."""

from __future__ import annotations

import pytest

from app.cli import main


def test_paper_validation_numbers(capsys):
    assert main(["stats", "binomial", "58", "90"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [
        "k=58 n=90 p0=0.5 alternative=greater",
        "exact binomial p = 0.004023",
        "normal approximation (continuity corrected) p = 0.004204",
    ]


def test_other_alternatives_and_null_rate(capsys):
    assert main(["stats", "binomial", "58", "90", "--alternative", "two-sided"]) == 0
    out = capsys.readouterr().out
    # p0 = 0.5 is symmetric, so two-sided is twice the one-tailed 0.004023 (0.0080459...).
    assert "alternative=two-sided" in out
    assert "exact binomial p = 0.008046" in out
    assert main(["stats", "binomial", "3", "15", "--p", "0.1"]) == 0
    out = capsys.readouterr().out
    # scipy.stats.binomtest's documented example: 0.18406...
    assert "k=3 n=15 p0=0.1 alternative=greater" in out
    assert "exact binomial p = 0.184061" in out
    # (C(20,0) + C(20,1) + C(20,2)) / 2**20 = 211 / 1048576
    assert main(["stats", "binomial", "2", "20", "--alternative", "less"]) == 0
    assert "exact binomial p = 0.000201" in capsys.readouterr().out


def test_the_null_rate_is_echoed_as_given_not_rounded_to_one_it_refuses(capsys):
    assert main(["stats", "binomial", "58", "90", "--p", "0.999999999"]) == 0
    assert "p0=0.999999999 " in capsys.readouterr().out


def test_tiny_p_values_are_not_printed_as_zero(capsys):
    assert main(["stats", "binomial", "90", "90"]) == 0
    out = capsys.readouterr().out
    # 0.5 ** 90 = 8.08e-28
    assert "exact binomial p = 8.078e-28" in out


def test_p_values_below_the_smallest_float_are_given_by_their_power_of_ten(capsys):
    # 0.5 ** 2000 = 10 ** (-2000 log10 2) = 10 ** -602.06: 8.710e-603, far below 2.2e-308
    assert main(["stats", "binomial", "2000", "2000"]) == 0
    out = capsys.readouterr().out
    assert "exact binomial p = 8.710e-603" in out
    # the normal approximation has no log form: it says it is below the smallest float
    assert "normal approximation (continuity corrected) p < 2.2e-308" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["91", "90"], "K must not exceed N"),
        (["-1", "90"], "K must be >= 0"),
        (["0", "0"], "N must be at least 1"),
        (["5", "10", "--p", "1"], "--p must be strictly between 0 and 1"),
        (["5", "10", "--p", "0"], "--p must be strictly between 0 and 1"),
        (["5", "10", "--p", "nan"], "--p must be strictly between 0 and 1"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(capsys, argv, message):
    assert main(["stats", "binomial", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err.strip()
    assert err.startswith("affecta: stats binomial: ")
    assert message in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "argv",
    [["5"], ["five", "10"], ["5", "10", "--alternative", "both"], []],
)
def test_malformed_command_lines_are_usage_errors(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(["stats", "binomial", *argv] if argv else ["stats"])
    assert exc.value.code == 2
    assert "affecta: error:" in capsys.readouterr().err
