"""The context map follows the paper's rules exactly and says clearly what is wrong with input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from app.context_map import ContextMap

# ----------------------------------------------------------------------------- a plain oracle
# The rule written the slowest, most literal way: a loop over nodes with math.hypot and round().


def literal_update(vectors, weights, x, lr, radius=None):
    rows, cols, _ = vectors.shape
    present = [i for i in range(len(x)) if not math.isnan(x[i])]
    best, best_d = None, math.inf
    for r in range(rows):
        for c in range(cols):
            d = sum(weights[i] * (x[i] - vectors[r, c, i]) ** 2 for i in present)
            if d < best_d:  # strict: the first (lowest row-major) node keeps a tie
                best, best_d = (r, c), d
    out = vectors.copy()
    for r in range(rows):
        for c in range(cols):
            steps = round(math.hypot(r - best[0], c - best[1]))
            if radius is not None and steps > radius:
                continue
            rate = lr * 0.5**steps
            for i in present:
                out[r, c, i] = vectors[r, c, i] + rate * (x[i] - vectors[r, c, i])
    return best, out


small_maps = st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 4))


@settings(max_examples=150, deadline=None)
@given(
    shape=small_maps,
    seed=st.integers(0, 2**31),
    lr=st.floats(0.01, 1.0),
    radius=st.one_of(st.none(), st.floats(0, 6)),
    data=st.data(),
)
def test_update_moves_every_node_as_the_literal_rule_says(shape, seed, lr, radius, data):
    rows, cols, n = shape
    weights = data.draw(arrays(np.float64, n, elements=st.floats(0.0, 5.0)))
    if not np.any(weights > 0):
        weights[0] = 1.0
    x = data.draw(arrays(np.float64, n, elements=st.floats(-0.5, 1.5)))
    cm = ContextMap(rows, cols, n, weights=weights, learning_rate=lr, seed=seed, radius=radius)
    before = cm.vectors.copy()
    expected_node, expected = literal_update(before, weights, x, lr, radius)
    assert cm.locate(x) == expected_node
    assert np.array_equal(cm.vectors, before), "locate must change nothing"
    assert cm.update(x) == expected_node
    np.testing.assert_allclose(cm.vectors, expected, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31), data=st.data())
def test_missing_attributes_are_left_out_of_distance_and_update(seed, data):
    cm = ContextMap(4, 5, 3, weights=[1.0, 2.0, 0.5], seed=seed)
    x = data.draw(arrays(np.float64, 3, elements=st.floats(0, 1)))
    gone = data.draw(st.integers(0, 2))
    x[gone] = np.nan
    before = cm.vectors.copy()
    expected_node, expected = literal_update(before, cm.weights, x, cm.learning_rate)
    assert cm.update(x) == expected_node
    np.testing.assert_allclose(cm.vectors, expected, atol=1e-12)
    assert np.array_equal(cm.vectors[:, :, gone], before[:, :, gone])


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**31), x=arrays(np.float64, 2, elements=st.floats(0, 1)))
def test_update_never_moves_a_node_past_the_input(seed, x):
    cm = ContextMap(5, 5, 2, seed=seed, learning_rate=1.0)
    before = cm.vectors.copy()
    cm.update(x)
    # every node moves toward x by a share in (0, 1]: no overshoot, no moving away
    gap_before = np.abs(x - before)
    gap_after = np.abs(x - cm.vectors)
    assert np.all(gap_after <= gap_before + 1e-12)


def test_winner_gets_full_rate_and_neighbours_halve_per_rounded_step():
    cm = ContextMap(5, 5, 1, learning_rate=0.5, seed=1)
    start = np.zeros((5, 5, 1))
    start[2, 2, 0] = 0.9  # the winner for x = 1
    cm.vectors = start
    before = cm.vectors.copy()
    assert cm.update([1.0]) == (2, 2)
    moved = (cm.vectors - before)[:, :, 0] / (1.0 - before[:, :, 0])
    assert moved[2, 2] == pytest.approx(0.5)
    assert moved[2, 3] == pytest.approx(0.25)  # distance 1
    assert moved[3, 3] == pytest.approx(0.25)  # diagonal 1.41 rounds to 1 step
    assert moved[2, 4] == pytest.approx(0.125)  # distance 2
    assert moved[3, 4] == pytest.approx(0.125)  # 2.24 rounds to 2
    assert moved[4, 4] == pytest.approx(0.0625)  # 2.83 rounds to 3


def test_radius_leaves_far_nodes_alone():
    cm = ContextMap(7, 7, 1, seed=3, radius=1)
    start = np.zeros((7, 7, 1))
    start[3, 3, 0] = 1.0
    cm.vectors = start
    cm.update([1.0])
    changed = cm.vectors[:, :, 0] != 0
    changed[3, 3] = False  # the winner sat on the input and did not move
    rows, cols = np.nonzero(changed)
    assert len(rows) == 8  # the 8 neighbours within one rounded step
    assert all(max(abs(r - 3), abs(c - 3)) == 1 for r, c in zip(rows, cols, strict=True))


def test_ties_go_to_lowest_row_major_node():
    cm = ContextMap(3, 3, 2, seed=0)
    start = np.full((3, 3, 2), 0.5)
    cm.vectors = start
    assert cm.locate([0.5, 0.5]) == (0, 0)
    start[2, 1] = [0.1, 0.1]
    start[1, 2] = [0.1, 0.1]
    cm.vectors = start
    assert cm.locate([0.1, 0.1]) == (1, 2)


def test_weights_decide_which_node_is_nearer():
    cm = ContextMap(1, 2, 2, seed=0, weights=[1.0, 0.0])
    cm.vectors = np.array([[[0.0, 1.0], [1.0, 0.0]]])
    assert cm.locate([0.1, 0.0]) == (0, 0)  # only attribute 0 counts
    cm.weights = np.array([0.0, 1.0])
    assert cm.locate([0.1, 0.0]) == (0, 1)


def test_vectors_cannot_be_changed_behind_the_maps_back():
    cm = ContextMap(3, 3, 2, seed=0)
    with pytest.raises(ValueError, match="read-only"):
        cm.vectors[0, 0, 0] = 5.0


def test_update_after_locate_on_the_same_input_matches_a_fresh_update():
    a = ContextMap(6, 6, 3, seed=9)
    b = ContextMap(6, 6, 3, seed=9)
    rng = np.random.default_rng(4)
    for x in rng.random((40, 3)):
        assert a.locate(x) == b.locate(x)
        # a re-uses the distances from locate; b recomputes them after an unrelated change
        b.weights = b.weights
        assert a.update(x) == b.update(x)
        assert a.locate(x) == b.locate(x)  # the map moved: located afresh
    assert a == b


def test_looking_at_other_inputs_between_locate_and_update_changes_nothing():
    """A notebook's locate(x), then distances() or a quality figure for other inputs, then
    update(x): the update is x's own, as on a map that never looked elsewhere."""
    looked = ContextMap(6, 6, 3, seed=9)
    fresh = ContextMap(6, 6, 3, seed=9)
    rng = np.random.default_rng(5)
    others = rng.random((8, 3))
    for x in rng.random((20, 3)):
        looked.locate(x)
        kept = looked.distances(others[0])
        looked.distances(others[1])
        looked.quantization_error(others)
        assert np.array_equal(kept, fresh.distances(others[0]))  # a result the caller keeps
        assert looked.update(x) == fresh.update(x)
    assert looked == fresh


def test_initial_vectors_are_uniform_in_unit_interval_and_seeded():
    a = ContextMap(10, 10, 3, seed=42)
    b = ContextMap(10, 10, 3, seed=42)
    c = ContextMap(10, 10, 3, seed=43)
    assert a.vectors.shape == (10, 10, 3)
    assert np.all((a.vectors >= 0) & (a.vectors < 1))
    assert np.array_equal(a.vectors, b.vectors)
    assert not np.array_equal(a.vectors, c.vectors)
    big = ContextMap(50, 50, 4, seed=7).vectors.ravel()
    # mean and spread of U[0,1) (10,000 values: standard error of the mean ~0.003)
    assert abs(big.mean() - 0.5) < 0.015
    assert abs(big.std() - 1 / math.sqrt(12)) < 0.015


# ----------------------------------------------------------------------------- votes


def test_vote_spreads_with_the_halving_neighbourhood():
    cm = ContextMap(5, 5, 1, n_behaviors=4, seed=0)
    cm.record_vote((2, 2), winner=1, loser=3)
    h = cm.neighbourhood((2, 2))
    assert np.array_equal(cm.wins[:, :, 1], h)
    assert np.array_equal(cm.votes[:, :, 1], h)
    assert np.array_equal(cm.votes[:, :, 3], h)
    assert not cm.wins[:, :, [0, 2, 3]].any()
    assert not cm.votes[:, :, [0, 2]].any()
    assert h[2, 2] == 1.0 and h[2, 3] == 0.5 and h[4, 4] == 0.125


def test_fitness_at_the_voted_node_is_the_papers_raw_ratio():
    cm = ContextMap(10, 10, 1, seed=0)
    node = (4, 6)
    # 11 duels for behaviour 2: won 8
    for _ in range(8):
        cm.record_vote(node, winner=2, loser=0)
    for _ in range(3):
        cm.record_vote(node, winner=1, loser=2)
    fit = cm.fitness(node)
    assert fit[2] == pytest.approx(8 / 11)
    assert fit[1] == pytest.approx(1.0)
    assert fit[0] == pytest.approx(0.0)
    assert math.isnan(fit[3])
    # a neighbour sees the same ratios, since every share is scaled alike
    np.testing.assert_allclose(cm.fitness((4, 7)), fit, equal_nan=True)


def test_best_behavior_none_without_votes_and_tie_rule():
    cm = ContextMap(3, 3, 1, seed=0, radius=0)
    assert cm.best_behavior((1, 1)) is None
    cm.record_vote((1, 1), winner=3, loser=0)
    assert cm.best_behavior((1, 1)) == 3
    assert cm.best_behavior((0, 0)) is None  # radius 0: the vote stayed at (1, 1)
    cm.record_vote((1, 1), winner=2, loser=0)
    cm.record_vote((1, 1), winner=2, loser=1)
    # 2 and 3 both have fitness 1.0; 2 took part in more votes
    assert cm.best_behavior((1, 1)) == 2
    bm = cm.best_behavior_map()
    assert bm[1, 1] == 2 and (bm == -1).sum() == 8


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda cm: cm.locate([0.1, 0.2]), "3 attribute values"),
        (lambda cm: cm.update([0.1, np.inf, 0.2]), "inf"),
        (lambda cm: cm.update([np.nan, np.nan, np.nan]), "every attribute"),
        (lambda cm: cm.record_vote((10, 0), 1, 2), "outside the 10x10 grid"),
        (lambda cm: cm.record_vote((0, -1), 1, 2), "outside"),
        (lambda cm: cm.record_vote((0, 0), 1, 1), "different"),
        (lambda cm: cm.record_vote((0, 0), 4, 1), "out of range"),
        (lambda cm: cm.record_vote((0, 0), 0, -1), "out of range"),
        (lambda cm: cm.fitness((0,)), "(row, col)"),
        (lambda cm: setattr(cm, "vectors", np.zeros((10, 10, 2))), "shape"),
    ],
)
def test_bad_input_names_the_problem(call, message):
    cm = ContextMap(10, 10, 3, seed=0)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        call(cm)


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        ([1, -1, 1], "negative"),
        ([0, 0, 0], "all be zero"),
        ([1, np.inf, 1], "finite"),
        ([1, 1], "one value per attribute"),
    ],
)
def test_bad_weights_are_refused(weights, message):
    with pytest.raises(ValueError, match=message):
        ContextMap(10, 10, 3, weights=weights)


def test_an_input_whose_present_attributes_weigh_nothing_is_refused():
    cm = ContextMap(3, 3, 2, weights=[1.0, 0.0])
    with pytest.raises(ValueError, match="weight 0"):
        cm.locate([np.nan, 0.3])


# ----------------------------------------------------------------------------- persistence


def test_save_load_round_trip_is_exact(tmp_path):
    cm = ContextMap(
        6,
        7,
        3,
        n_behaviors=4,
        weights=[1, 2, 0.5],
        seed=5,
        radius=3,
        attributes=["time_of_drive", "audio_level", "hue"],
    )
    rng = np.random.default_rng(0)
    for _ in range(50):
        node = cm.update(rng.random(3))
        a, b = rng.choice(4, 2, replace=False)
        cm.record_vote(node, int(a), int(b))
    path = tmp_path / "map.npz"
    cm.save(path)
    back = ContextMap.load(path)
    assert back == cm
    assert back.attributes == ("time_of_drive", "audio_level", "hue")
    assert back.radius == 3 and back.learning_rate == cm.learning_rate
    # and behaves identically afterwards
    x = rng.random(3)
    assert back.update(x) == cm.update(x)
    assert back == cm


def test_load_refuses_other_files_and_shapes(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a saved context map"):
        ContextMap.load(junk)
    other = tmp_path / "other.npz"
    np.savez(other, something=np.zeros(3))
    with pytest.raises(ValueError, match="not a saved context map"):
        ContextMap.load(other)
    good = tmp_path / "good.npz"
    ContextMap(4, 4, 2).save(good)
    with pytest.raises(ValueError, match="rows=4, expected 10"):
        ContextMap.load(good, rows=10)
    with pytest.raises(ValueError, match="no such file"):
        ContextMap.load(tmp_path / "missing.npz")


# ----------------------------------------------------------------------------- quality figures


def test_quality_figures_on_a_map_that_has_learned_two_clusters():
    rng = np.random.default_rng(1)
    cm = ContextMap(8, 8, 2, seed=1)
    low = rng.normal([0.2, 0.2], 0.02, size=(200, 2))
    high = rng.normal([0.8, 0.8], 0.02, size=(200, 2))
    data = np.concatenate([low, high])
    qe_before = cm.quantization_error(data)
    for x in rng.permutation(data):
        cm.update(x)
    qe_after = cm.quantization_error(data)
    assert qe_after < qe_before / 3
    hits = cm.hit_counts(data)
    assert hits.sum() == 400
    assert 0.0 <= cm.topographic_error(data) <= 1.0
    u = cm.u_matrix()
    assert u.shape == (8, 8) and np.all(u >= 0)
    # the two clusters end up in different nodes
    assert cm.locate([0.2, 0.2]) != cm.locate([0.8, 0.8])


def test_topographic_error_counts_non_adjacent_second_best():
    cm = ContextMap(1, 3, 1, seed=0)
    cm.vectors = np.array([[[0.0], [1.0], [0.1]]])
    # best (0,0), second (0,2): two columns apart -> an error
    assert cm.topographic_error([[0.0]]) == 1.0
    # best (0,1), second (0,2): neighbours -> no error
    assert cm.topographic_error([[0.9]]) == 0.0


# ----------------------------------------------------------------------------- MiniSom oracle


def minisom_like(cm: ContextMap, seed: int):
    """MiniSom configured to the paper's rule: constant rate, halving neighbourhood,
    the same initial vectors, weights applied by scaling inputs and vectors by sqrt(w)."""
    minisom = pytest.importorskip("minisom")
    som = minisom.MiniSom(
        cm.rows,
        cm.cols,
        cm.n_attributes,
        sigma=1.0,
        learning_rate=cm.learning_rate,
        decay_function=lambda lr, t, max_iter: lr,
        random_seed=seed,
    )
    scale = np.sqrt(cm.weights)
    som._weights = (cm.vectors * scale).copy()
    rr, cc = np.meshgrid(np.arange(cm.rows), np.arange(cm.cols), indexing="ij")

    def halving(c, sigma):
        return 0.5 ** np.rint(np.hypot(rr - c[0], cc - c[1]))

    som.neighborhood = halving
    return som, scale


def test_oracle_against_minisom_with_the_same_rule():
    cm = ContextMap(10, 10, 3, weights=[2.0, 1.0, 0.5], learning_rate=0.3, seed=11)
    som, scale = minisom_like(cm, 11)
    rng = np.random.default_rng(2)
    for t, x in enumerate(rng.random((300, 3))):
        ours = cm.update(x)
        theirs = som.winner(x * scale)
        som.update(x * scale, theirs, t, 300)
        assert ours == tuple(int(v) for v in theirs)
    np.testing.assert_allclose(cm.vectors, som.get_weights() / scale, rtol=1e-9, atol=1e-12)


def test_best_behavior_follows_the_rule_it_is_given():
    """Figure 4 and the reports name a node's best by the strategy the robot performs by."""
    from app.learning import ThompsonStrategy

    cm = ContextMap(3, 3, 1, seed=0, radius=0)
    cm.record_vote((1, 1), winner=0, loser=3)
    for i in range(10):
        cm.record_vote((1, 1), winner=1 if i < 8 else 2, loser=2 if i < 8 else 1)
    thompson = ThompsonStrategy()
    assert cm.best_behavior((1, 1)) == 0  # fitness: 1/1 beats 8/10
    assert cm.best_behavior((1, 1), thompson.best) == 1  # posterior mean: 9/12 beats 2/3
    assert cm.best_behavior_map(thompson.best)[1, 1] == 1
    assert cm.best_behavior((0, 0), thompson.best) is None
