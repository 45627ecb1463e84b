"""Simulated people prefer what the paper found, vary between persons, and are reproducible."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.sim.people import PeopleSchedule, PreferenceModel
from app.sim.room import PAPER_ROOMS


def test_paper_rooms_favour_what_the_paper_found():
    model = PreferenceModel()
    large, small = PAPER_ROOMS["6x5"].area, PAPER_ROOMS["2x3"].area
    fit_large = model.expected_fitness(large)
    fit_small = model.expected_fitness(small)
    assert int(np.argmax(fit_large)) == 2 and int(np.argmin(fit_large)) == 0
    assert int(np.argmax(fit_small)) == 1 and int(np.argmin(fit_small)) == 3
    # within ten points of the paper's percentages
    assert fit_large[2] == pytest.approx(0.73, abs=0.1)
    assert fit_large[0] == pytest.approx(0.20, abs=0.1)
    assert fit_small[1] == pytest.approx(0.667, abs=0.1)
    assert fit_small[3] == pytest.approx(0.273, abs=0.1)


def test_the_population_average_is_the_integral_over_peoples_offsets():
    """win_matrix against the same integral done another way: a trapezoid over a fine grid
    of offsets weighted by their normal density, in the paper's three rooms."""
    model = PreferenceModel()
    sd = model.person_sd
    xs = np.linspace(-10 * sd, 10 * sd, 1001)
    density = np.exp(-(xs**2) / (2 * sd * sd)) / (sd * np.sqrt(2 * np.pi))
    for area in (6.0, 16.0, 30.0):
        expected = np.full((4, 4), 0.5)
        for a, b in itertools.permutations(range(4), 2):
            p = np.array([model.win_probability(area, a, b, x) for x in xs])
            expected[a, b] = np.trapezoid(p * density, xs)
        assert np.abs(model.win_matrix(area) - expected).max() < 1e-6, area


def test_preferred_intensity_grows_with_room_size():
    model = PreferenceModel()
    ideals = [model.ideal_intensity(a) for a in (4, 6, 12, 16, 30, 60)]
    assert ideals == sorted(ideals)
    assert model.true_best(4) <= model.true_best(16) <= model.true_best(60)


def test_simulated_votes_match_the_model_probability():
    model = PreferenceModel()
    schedule = PeopleSchedule(model=model, seed=3)
    person = schedule.add_people(1, start=0.0)[0]
    rng = np.random.default_rng(0)
    n = 4000
    wins = sum(person.vote(model, 30.0, 2, 0, rng) == 2 for _ in range(n))
    p = model.win_probability(30.0, 2, 0, person.offset)
    sd = np.sqrt(p * (1 - p) / n)
    assert abs(wins / n - p) < 4 * sd
    assert model.win_probability(30.0, 2, 0) + model.win_probability(30.0, 0, 2) == pytest.approx(1)


def test_schedule_is_seeded_and_people_follow_one_another():
    a = PeopleSchedule(seed=11)
    b = PeopleSchedule(seed=11)
    pa, pb = a.add_people(6, start=0.0), b.add_people(6, start=0.0)
    assert pa == pb
    for first, second in itertools.pairwise(pa):
        assert first.leaves <= second.arrives
    for p in pa:
        assert 1.0 <= p.distance_m <= 2.0
        assert p.leaves - p.arrives >= 60
    mid = (pa[2].arrives + pa[2].leaves) / 2
    assert a.present_at(mid) is pa[2]
    assert a.present_at(pa[-1].leaves + 1) is None
    assert a.next_arrival(pa[0].arrives - 1) == pa[0].arrives


def test_people_who_never_answer_give_no_vote():
    schedule = PeopleSchedule(seed=1, no_answer=1.0)
    person = schedule.add_people(1, start=0.0)[0]
    assert person.vote(schedule.model, 20.0, 0, 1, schedule.rng) is None


@pytest.mark.parametrize("kwargs", [{"lapse": 1.0}, {"sharpness": 0.0}, {"person_sd": -1}])
def test_bad_models_are_refused(kwargs):
    with pytest.raises(ValueError):
        PreferenceModel(**kwargs)
