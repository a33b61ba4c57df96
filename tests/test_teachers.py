"""Scripted teachers: each B-Pref noise model and the simulated VLM give their defined statistics."""

import numpy as np
import pytest

from rlvlmf_jax.oracle.base import EQUAL, FIRST, NO_PREFERENCE, SECOND, Oracle, PairBatch, Reason
from rlvlmf_jax.oracle.teachers import (Delayed, GTPreference, NoiseModel, SimulatedVLM,
                                        VLMErrorProfile, random_state, segment_returns,
                                        set_random_state)

N = 40_000


def _pairs(progress_a, progress_b):
    n = len(progress_a)
    blank = np.zeros((n, 1, 1, 3), np.uint8)  # teachers never look at pixels
    return PairBatch(blank, blank, np.asarray(progress_a), np.asarray(progress_b))


@pytest.fixture(scope="module")
def synthetic():
    rng = np.random.default_rng(0)
    return rng.random(N), rng.random(N)


def test_perfect_oracle_is_the_ground_truth(synthetic):
    pa, pb = synthetic
    out = GTPreference().label(_pairs(pa, pb))
    np.testing.assert_array_equal(out.labels, np.where(pb > pa, SECOND, FIRST))
    assert set(out.reasons) == {Reason.OK}
    assert isinstance(GTPreference(), Oracle)


def test_exact_ties_are_a_fair_coin_not_the_first_image():
    """Progress ties (a drawer not yet moved): the rational teacher and the simulated
    VLM pick either image half the time. B-Pref's rule named the first every time."""
    n = 20_000
    same = np.zeros(n)
    gt = GTPreference(seed=1).label(_pairs(same, same)).labels
    assert set(np.unique(gt)) == {FIRST, SECOND}
    assert abs(np.mean(gt == SECOND) - 0.5) < 0.02
    vlm = SimulatedVLM(seed=1).label(_pairs(same, same)).labels
    answered = vlm[vlm != NO_PREFERENCE]
    assert abs(np.mean(answered == SECOND) - 0.5) < 0.02
    # pairs without ties keep their labels and their random stream
    pa, pb = np.array([0.1, 0.4]), np.array([0.3, 0.2])
    np.testing.assert_array_equal(GTPreference().label(_pairs(pa, pb)).labels, [SECOND, FIRST])


def test_stochastic_teacher_follows_bradley_terry(synthetic):
    pa, pb = synthetic
    beta = 5.0
    labels = GTPreference(NoiseModel(beta=beta), seed=1).label(_pairs(pa, pb)).labels
    delta = pb - pa
    for lo in np.arange(-1.0, 1.0, 0.25):
        sel = (delta >= lo) & (delta < lo + 0.25)
        expected = np.mean(1 / (1 + np.exp(-beta * delta[sel])))
        assert abs(np.mean(labels[sel] == SECOND) - expected) < 0.03


def test_myopia_changes_the_choice_but_not_skip_or_equal():
    """B-Pref's get_label: skip and equal read the plain segment sums, only the choice
    the discounted ones (hand-computed, gamma 0.5 on two-frame segments)."""
    equal = GTPreference(NoiseModel(gamma=0.5, equal_threshold=0.1)).label(
        _pairs(np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])))
    assert equal.labels.tolist() == [EQUAL]  # sums 1 and 1, though 0.5 and 1 discounted
    chosen = GTPreference(NoiseModel(gamma=0.5)).label(
        _pairs(np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])))
    assert chosen.labels.tolist() == [SECOND]  # the later frame weighs more
    pa, pb = np.array([[0.3, 0.0], [0.0, 0.3]]), np.array([[0.1, 0.0], [0.0, 0.2]])
    kept = GTPreference(NoiseModel(gamma=0.5, skip_threshold=0.2)).label(_pairs(pa, pb))
    # row 0: plain max 0.3 > 0.2 is kept, though its discounted max is 0.15; row 1 too
    assert kept.labels.tolist() == [FIRST, FIRST]
    at = GTPreference(NoiseModel(skip_threshold=0.3)).label(_pairs(pa, pb))
    assert at.labels.tolist() == [NO_PREFERENCE, NO_PREFERENCE]  # max == threshold: skipped


def test_mistake_rate(synthetic):
    pa, pb = synthetic
    labels = GTPreference(NoiseModel(epsilon=0.2), seed=2).label(_pairs(pa, pb)).labels
    wrong = labels != np.where(pb > pa, SECOND, FIRST)
    assert abs(wrong.mean() - 0.2) < 0.01


def test_skip_and_equal(synthetic):
    pa, pb = synthetic
    out = GTPreference(NoiseModel(skip_threshold=0.3, equal_threshold=0.05)).label(_pairs(pa, pb))
    skip = np.maximum(pa, pb) <= 0.3
    equal = (np.abs(pb - pa) < 0.05) & ~skip
    np.testing.assert_array_equal(out.labels[skip], NO_PREFERENCE)
    np.testing.assert_array_equal(out.labels[equal], EQUAL)
    rest = ~skip & ~equal
    np.testing.assert_array_equal(out.labels[rest], np.where(pb > pa, SECOND, FIRST)[rest])
    assert np.array(out.reasons)[skip].tolist() == [Reason.SKIP] * skip.sum()


def test_myopic_teacher_weighs_the_end_of_a_segment():
    """Segment a is better on the whole, b at the end: a plain teacher picks a, a myopic one b."""
    a = np.array([[1.0, 1.0, 1.0, 0.0]])
    b = np.array([[0.0, 0.0, 0.0, 2.0]])
    assert segment_returns(a, 0.5) == pytest.approx(0.875)  # 1/8 + 1/4 + 1/2 + 0
    assert GTPreference().label(_pairs(a, b)).labels[0] == FIRST
    assert GTPreference(NoiseModel(gamma=0.5)).label(_pairs(a, b)).labels[0] == SECOND


def test_simulated_vlm_matches_its_profile(synthetic):
    pa, pb = synthetic
    profile = VLMErrorProfile()
    out = SimulatedVLM(profile, seed=3).label(_pairs(pa, pb))
    gap = np.abs(pb - pa)
    truth = np.where(pb > pa, SECOND, FIRST)
    correct, unsure = [], []
    for lo in np.arange(0.0, 0.9, 0.1):
        sel = (gap >= lo) & (gap < lo + 0.1)
        answered = sel & (out.labels != NO_PREFERENCE)
        mid = np.mean(gap[sel])
        unsure.append(np.mean(out.labels[sel] == NO_PREFERENCE))
        correct.append(np.mean(out.labels[answered] == truth[answered]))
        assert abs(unsure[-1] - profile.unsure(mid)) < 0.04
        assert abs(correct[-1] - profile.correct(mid)) < 0.05
    # The paper's trend: more correct and fewer unsure as the gap grows.
    assert correct[-1] > correct[0] + 0.3 and unsure[-1] < unsure[0] - 0.25


def test_teachers_are_seeded_and_need_progress(synthetic):
    pa, pb = synthetic
    a = SimulatedVLM(seed=7).label(_pairs(pa[:100], pb[:100])).labels
    b = SimulatedVLM(seed=7).label(_pairs(pa[:100], pb[:100])).labels
    np.testing.assert_array_equal(a, b)
    blank = np.zeros((2, 1, 1, 3), np.uint8)
    with pytest.raises(ValueError, match="ground-truth progress"):
        GTPreference().label(PairBatch(blank, blank))
    with pytest.raises(ValueError, match="epsilon"):
        NoiseModel(epsilon=2.0)


@pytest.mark.parametrize("make", [
    lambda: GTPreference(NoiseModel(epsilon=0.3), seed=3),
    lambda: SimulatedVLM(seed=3),
    lambda: Delayed(SimulatedVLM(seed=3), latency_s=0.0),
])
def test_a_restored_random_stream_continues_where_it_was_saved(synthetic, make):
    """What a checkpoint keeps of a noisy teacher: a fresh teacher given the saved state
    labels the next session as the one that was never stopped does."""
    pa, pb = synthetic
    first, second = _pairs(pa[:500], pb[:500]), _pairs(pa[500:1000], pb[500:1000])
    whole = make()
    whole.label(first)
    saved = random_state(whole)
    expected = whole.label(second).labels
    resumed = make()
    assert set_random_state(resumed, saved)
    np.testing.assert_array_equal(resumed.label(second).labels, expected)
    assert not np.array_equal(make().label(second).labels, expected)  # fresh noise differs


def test_oracles_without_a_random_stream_say_so():
    class Plain:
        def label(self, pairs):
            raise AssertionError("not called")

    assert random_state(Plain()) is None
    assert set_random_state(Plain(), None)
    assert not set_random_state(Plain(), '{"state": 1}')
    with pytest.raises(ValueError, match="no random stream"):
        Delayed(Plain(), 0.0).set_random_state('{"state": 1}')
