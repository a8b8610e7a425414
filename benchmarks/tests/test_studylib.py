"""The one verdict rule of the studies' claims tables (studylib), against hand computations."""

import math

import numpy as np
import pytest
import studylib


def test_mean_std_is_the_sample_std():
    assert studylib.mean_std([0.73, 0.93, 0.93], ".3f") == "0.863 ± 0.115"  # ddof 1: 0.1155; ddof 0 was 0.094
    assert studylib.mean_std([0.5]) == "0.50" and studylib.mean_std([]) == "-"


def test_a_gap_decides_only_past_twice_the_combined_standard_error():
    a = studylib.estimate([0.8, 0.9, 1.0])  # mean 0.9, s 0.1, SE 0.1 / sqrt(3)
    b = studylib.estimate([0.5, 0.6, 0.7])
    assert a.std == pytest.approx(0.1) and a.se == pytest.approx(0.1 / math.sqrt(3))
    d, threshold, winner = studylib.compare(a, b)
    # Welch-Satterthwaite: (2 v)^2 / (2 v^2 / 2) = 4 degrees of freedom; t(0.975, 4) = 2.7764
    assert d == pytest.approx(0.3) and threshold == pytest.approx(2.7764 * math.sqrt(2 * 0.01 / 3), rel=1e-4)
    assert winner == "a"
    close = studylib.estimate([0.8, 0.85, 0.9])  # d 0.05 against a threshold of about 0.2: a tie
    assert studylib.compare(close, a)[2] == "tie"
    assert studylib.verdict(a, b) == "agree" and studylib.verdict(b, a) == "disagree"
    assert studylib.verdict(close, a) == "inconclusive" and studylib.verdict(a, b, expect="b") == "disagree"


def test_shared_placements_add_the_binomial_error_and_own_placements_do_not():
    rates = [0.73, 0.93, 0.93]
    shared = studylib.rate_estimate(rates, rollouts=60, shared=True)
    p = (np.mean(rates) * 60 + 2) / 64  # Agresti-Coull
    assert shared.shared_error == pytest.approx(math.sqrt(p * (1 - p) / 64))
    assert shared.se == pytest.approx(math.sqrt(np.var(rates, ddof=1) / 3 + p * (1 - p) / 64))
    own = studylib.rate_estimate(rates, rollouts=60, shared=False)
    assert own.shared_error == 0.0 and own.se == pytest.approx(math.sqrt(np.var(rates, ddof=1) / 3))
    for shared_set in (True, False):  # one seed: the binomial error alone, placements shared or not
        one = studylib.rate_estimate([0.22], rollouts=100, shared=shared_set)
        assert one.std is None and one.se == pytest.approx(math.sqrt(0.2308 * 0.7692 / 104), rel=1e-3)
    assert "one seed" in one.text(".0%")
    perfect = studylib.rate_estimate([1.0], rollouts=100, shared=True)  # never a zero error at 100 %
    assert perfect.se == pytest.approx(math.sqrt((102 / 104) * (2 / 104) / 104))
    d, threshold, _ = studylib.compare(perfect, studylib.rate_estimate([0.96], 100, shared=True))
    assert threshold == pytest.approx(1.96 * math.sqrt(perfect.se ** 2 + (98 / 104) * (6 / 104) / 104), rel=1e-3)


def test_the_issues_lcbc_example_is_a_tie_under_the_rule():
    """LIV one-hot 73 / 93 / 93 vs CLIP one-hot 80 / 75 / 73 (60 shared rollouts each): +11 points was read
    as 'LIV beats CLIP'; with the sample std and the placement noise it is a tie."""
    liv = studylib.rate_estimate([0.7333, 0.9333, 0.9333], 60, shared=True)
    clip = studylib.rate_estimate([0.80, 0.75, 0.7333], 60, shared=True)
    d, threshold, winner = studylib.compare(liv, clip)
    assert d == pytest.approx(0.1056, abs=1e-3) and threshold > d and winner == "tie"


def test_paired_episode_errors_replace_the_two_unpaired_ones():
    rng = np.random.default_rng(0)
    hard = rng.normal(0.5, 0.3, size=30)  # per-episode difficulty both rows share
    a_eps, b_eps = [hard + 0.1 + rng.normal(0, 0.02, 30)], [hard + rng.normal(0, 0.02, 30)]
    a = studylib.estimate([float(np.mean(a_eps[0]))], studylib.episode_error(a_eps))
    b = studylib.estimate([float(np.mean(b_eps[0]))], studylib.episode_error(b_eps))
    assert studylib.compare(a, b)[2] == "tie"  # unpaired, the shared difficulty swamps the 0.1 gap
    paired = studylib.paired_error(a_eps, b_eps)
    assert paired == pytest.approx(np.std(a_eps[0] - b_eps[0], ddof=1) / math.sqrt(30))
    assert studylib.compare(a, b, paired)[2] == "a"
    line = studylib.claims_table([studylib.Claim("x beats y", "x", a, "y", b, paired_error=paired)])[2]
    assert "**agree** (one seed)" in line and "+0.10" in line
