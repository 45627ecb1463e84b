"""Simulated people: who comes to the robot, how long they stay, and how they vote.

The preference model is Bradley-Terry: behaviour ``b`` (intensity 0..3) has strength
``exp(u_b)`` with ``u_b = -sharpness * (b - ideal)**2``, where the ideal intensity grows with
the logarithm of the room's floor area (a bigger room wants bigger movements, as the paper
found). Each person's ideal is shifted by their own offset (people differ), and with
probability ``lapse`` a person answers at random (people are noisy). A person shown ``a`` then
``b`` prefers ``a`` with probability ``lapse/2 + (1 - lapse) * s_a / (s_a + s_b)``.

The defaults are tuned so the paper's rooms come out as the paper found them: in the 6x5 m
room intensity 2 is best (the paper measured 73% positive) and 0 worst (20%); in the 2x3 m
room 1 is best (66.7%) and 3 worst (27.3%). :func:`expected_fitness` computes what a robot
that showed uniformly random pairs would measure, which is how the paper's percentages read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

N_BEHAVIORS = 4
#: Gauss-Hermite nodes for the population average of :meth:`PreferenceModel.win_matrix`.
QUADRATURE_NODES = 64


@dataclass(frozen=True)
class PreferenceModel:
    """How strongly people in a room of a given size prefer each behaviour intensity."""

    #: ideal = intercept + slope * ln(area in m²): 2x3 m -> ~1.0, 4x4 m -> ~1.6, 6x5 m -> ~2.1.
    intercept: float = -0.224
    slope: float = 0.683
    #: How sharply preference falls off with distance from the ideal intensity.
    sharpness: float = 0.8
    #: Probability that a person answers at random.
    lapse: float = 0.3
    #: Spread (sd) of each person's personal shift of the ideal intensity.
    person_sd: float = 0.3
    n_behaviors: int = N_BEHAVIORS

    def __post_init__(self) -> None:
        if not 0 <= self.lapse < 1:
            raise ValueError(f"lapse must be in [0, 1), got {self.lapse}")
        if self.sharpness <= 0 or self.person_sd < 0:
            raise ValueError("sharpness must be > 0 and person_sd >= 0")

    def ideal_intensity(self, area_m2: float) -> float:
        """The intensity people in a room of this floor area like best, on average."""
        if area_m2 <= 0:
            raise ValueError(f"a room's area must be positive, got {area_m2}")
        return self.intercept + self.slope * math.log(area_m2)

    def utilities(self, area_m2: float, offset: float = 0.0) -> np.ndarray:
        """Bradley-Terry log-strengths of every behaviour, for a person with ``offset``."""
        ideal = self.ideal_intensity(area_m2) + offset
        b = np.arange(self.n_behaviors, dtype=np.float64)
        return -self.sharpness * (b - ideal) ** 2

    def win_probability(self, area_m2: float, a: int, b: int, offset: float = 0.0) -> float:
        """Probability that a person prefers behaviour ``a`` over ``b`` in this room."""
        if a == b:
            raise ValueError("a person compares two different behaviours")
        u = self.utilities(area_m2, offset)
        p = 1.0 / (1.0 + math.exp(u[b] - u[a]))
        return self.lapse / 2 + (1 - self.lapse) * p

    def win_matrix(self, area_m2: float, nodes: int = QUADRATURE_NODES) -> np.ndarray:
        """P(row beats column) averaged over the population of people (diagonal 0.5).

        The average over people's offsets, normal with sd ``person_sd``, is computed by
        Gauss-Hermite quadrature: for the default spread exact to about 1e-13 (to 1e-5 for
        an sd as wide as a whole intensity; more ``nodes`` for wider), where the Monte Carlo
        mean of 4000 draws it replaced was off in the third decimal (a validation pick's
        regret of .0436 for .0448), though quoted to four.
        """
        if self.person_sd > 0:
            x, w = np.polynomial.hermite.hermgauss(nodes)
            offsets, weights = math.sqrt(2.0) * self.person_sd * x, w / math.sqrt(math.pi)
        else:
            offsets, weights = np.zeros(1), np.ones(1)
        ideal = self.ideal_intensity(area_m2) + offsets[:, None]
        b = np.arange(self.n_behaviors, dtype=np.float64)
        u = -self.sharpness * (b[None, :] - ideal) ** 2  # (people, behaviours)
        diff = u[:, :, None] - u[:, None, :]
        p = self.lapse / 2 + (1 - self.lapse) / (1 + np.exp(-diff))
        out: np.ndarray = np.tensordot(weights, p, axes=1)
        np.fill_diagonal(out, 0.5)
        return out

    def expected_fitness(self, area_m2: float) -> np.ndarray:
        """Fitness each behaviour would get if shown against a uniformly random other one."""
        w = self.win_matrix(area_m2)
        n = self.n_behaviors
        return (w.sum(axis=1) - 0.5) / (n - 1)

    def true_best(self, area_m2: float) -> int:
        """The behaviour the population prefers (the Copeland/Borda winner of win_matrix)."""
        return int(np.argmax(self.expected_fitness(area_m2)))


@dataclass(frozen=True)
class SimPerson:
    """One simulated participant."""

    person_id: int
    offset: float  # personal shift of the ideal intensity
    distance_m: float  # where they sit, 1-2 m from the robot (as in the paper)
    bearing_deg: float  # where in the camera's view (0 = straight ahead)
    arrives: float  # clock seconds
    leaves: float
    answer_delay_s: float  # how long they take to answer a question
    answers: bool = True  # False: this person never answers (to exercise no-vote)

    def present(self, now: float) -> bool:
        return self.arrives <= now < self.leaves

    def vote(
        self,
        model: PreferenceModel,
        area_m2: float,
        first: int,
        second: int,
        rng: np.random.Generator,
    ) -> int | None:
        """The behaviour this person says fitted the room better, or None if they don't answer."""
        if not self.answers:
            return None
        p_first = model.win_probability(area_m2, first, second, self.offset)
        return first if rng.random() < p_first else second


@dataclass
class PeopleSchedule:
    """People arriving one after another, each staying about ten minutes (as in the paper).

    ``gap_s`` is the mean wait between one person leaving and the next arriving (exponential);
    ``stay_s`` the mean stay (normal, sd 15%, at least a minute). ``no_answer`` is the share
    of questions a person leaves unanswered (they look away, are distracted).
    """

    model: PreferenceModel = field(default_factory=PreferenceModel)
    stay_s: float = 600.0
    gap_s: float = 30.0
    no_answer: float = 0.0
    seed: int | None = None
    people: list[SimPerson] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.stay_s <= 0 or self.gap_s < 0:
            raise ValueError("stay_s must be > 0 and gap_s >= 0")
        if not 0 <= self.no_answer <= 1:
            raise ValueError(f"no_answer must be in [0, 1], got {self.no_answer}")
        self._rng = np.random.default_rng(self.seed)

    @property
    def rng(self) -> np.random.Generator:
        """The generator people's votes draw from (seeded with the schedule)."""
        return self._rng

    def add_people(self, count: int, start: float) -> list[SimPerson]:
        """Schedule ``count`` more people, the first arriving ``gap`` after ``start``."""
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        t = max([start, *[p.leaves for p in self.people]])
        added = []
        for _ in range(count):
            t += float(self._rng.exponential(self.gap_s)) if self.gap_s > 0 else 0.0
            stay = max(60.0, float(self._rng.normal(self.stay_s, 0.15 * self.stay_s)))
            person = SimPerson(
                person_id=len(self.people) + 1,
                offset=float(self._rng.normal(0.0, self.model.person_sd)),
                distance_m=float(self._rng.uniform(1.0, 2.0)),
                bearing_deg=float(self._rng.uniform(-15.0, 15.0)),
                arrives=t,
                leaves=t + stay,
                answer_delay_s=float(self._rng.uniform(1.5, 6.0)),
                answers=bool(self._rng.random() >= self.no_answer),
            )
            self.people.append(person)
            added.append(person)
            t = person.leaves
        return added

    def present_at(self, now: float) -> SimPerson | None:
        """The person in front of the robot at ``now``, if any."""
        for person in self.people:
            if person.present(now):
                return person
        return None

    def next_arrival(self, now: float) -> float | None:
        """When the next person arrives after ``now`` (None when nobody else is coming)."""
        later = [p.arrives for p in self.people if p.arrives > now]
        return min(later) if later else None
