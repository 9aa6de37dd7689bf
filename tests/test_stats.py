import math
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mwmjax.errors import MWMError
from mwmjax.stats import holm, mcnemar, mean_ci, paired_ci, t_quantile, t_test_p, verdict, wilson

# Two-sided 95 % critical values of Student's t from printed tables (e.g. NIST/SEMATECH e-Handbook).
T_TABLE = {1: 12.7062047, 2: 4.3026527, 3: 3.1824463, 4: 2.7764451, 9: 2.2621572, 10: 2.2281389, 30: 2.0422725,
           63: 1.9983405}


@pytest.mark.parametrize("dof,want", sorted(T_TABLE.items()))
def test_t_quantile_matches_tables(dof, want):
    assert t_quantile(0.95, dof) == pytest.approx(want, abs=2e-7)


def test_t_quantile_other_levels_and_the_normal_limit():
    assert t_quantile(0.99, 10) == pytest.approx(3.1692727, abs=2e-7)
    assert t_quantile(0.90, 5) == pytest.approx(2.0150484, abs=2e-7)
    assert t_quantile(0.95, 20000) == pytest.approx(1.959964, abs=2e-4)  # -> the normal 1.96


def test_paired_ci_by_hand():
    # d = 1..5: mean 3, sd sqrt(2.5), se sqrt(0.5), t(0.95, 4) = 2.7764451
    r = paired_ci([2, 4, 6, 8, 10], [1, 2, 3, 4, 5])
    half = 2.7764451 * math.sqrt(0.5)
    assert r["diff"] == pytest.approx(3.0)
    assert r["se"] == pytest.approx(math.sqrt(0.5))
    assert r["ci95"] == pytest.approx([3 - half, 3 + half], abs=1e-6)
    assert r["n"] == 5 and r["method"] == "t"


def test_pairing_is_what_gives_power():
    # The two methods differ by a small constant on samples whose spread is large: overlapping
    # separate intervals, but the paired interval excludes zero.
    rng = np.random.default_rng(0)
    base = rng.normal(0.3, 0.1, 64)
    a, b = base - 0.01 + rng.normal(0, 0.002, 64), base
    r = paired_ci(a, b)
    assert r["ci95"][1] < 0 and verdict(r) == "holds"
    sep = 1.96 * base.std() / 8
    assert abs(a.mean() - b.mean()) < 2 * sep  # the unpaired comparison could not tell


def test_bootstrap_agrees_with_t_on_a_normal_sample_and_is_seeded():
    rng = np.random.default_rng(1)
    a, b = rng.normal(0.1, 1.0, 400), np.zeros(400)
    t, bs = paired_ci(a, b), paired_ci(a, b, method="bootstrap")
    assert bs["ci95"] == pytest.approx(t["ci95"], abs=0.02)
    assert paired_ci(a, b, method="bootstrap") == bs


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=2, max_size=40), st.floats(-5, 5))
def test_laws_antisymmetry_and_shift(xs, shift):
    a = np.asarray(xs)
    b = np.roll(a, 1) * 0.5
    r, s = paired_ci(a, b), paired_ci(b, a)
    assert s["diff"] == pytest.approx(-r["diff"], abs=1e-9)
    assert s["ci95"] == pytest.approx([-r["ci95"][1], -r["ci95"][0]], abs=1e-9)
    sh = paired_ci(a + shift, b)
    assert sh["diff"] == pytest.approx(r["diff"] + shift, abs=1e-9)
    assert sh["ci95"][1] - sh["ci95"][0] == pytest.approx(r["ci95"][1] - r["ci95"][0], abs=1e-7)
    assert r["ci95"][0] <= r["diff"] <= r["ci95"][1]


def test_verdict_boundaries():
    ci = lambda lo, hi: {"ci95": [lo, hi]}  # noqa: E731
    assert verdict(ci(-0.2, -1e-9)) == "holds"
    assert verdict(ci(-0.2, 0.0)) == "inconclusive"
    assert verdict(ci(0.0, 0.3)) == "inconclusive"
    assert verdict(ci(1e-9, 0.3)) == "does not hold"
    # higher is better (PSNR, success): the mirror image
    assert verdict(ci(0.1, 2.0), lower_is_better=False) == "holds"
    assert verdict(ci(-2.0, -0.1), lower_is_better=False) == "does not hold"
    assert verdict(ci(-2.0, 0.1), lower_is_better=False) == "inconclusive"
    assert verdict(ci(0.0, 2.0), lower_is_better=False) == "inconclusive"  # touching 0 decides nothing
    assert verdict(ci(-2.0, 0.0), lower_is_better=False) == "inconclusive"


def test_documented_defaults_and_any_sample_shape():
    """The bootstrap's defaults are the documented 10,000 resamples from seed 0 (a report can be
    reproduced from its numbers), and per-sample values given as (n, 1) or (k, m) arrays count as
    their n = k·m flattened samples on both sides."""
    rng = np.random.default_rng(3)
    a, b = rng.normal(0.2, 1.0, 30), rng.normal(0.0, 1.0, 30)
    assert paired_ci(a, b, method="bootstrap") == paired_ci(a, b, method="bootstrap", resamples=10_000, seed=0)
    assert paired_ci(a, b, method="bootstrap") != paired_ci(a, b, method="bootstrap", seed=1)
    assert paired_ci(a, b, method="bootstrap") != paired_ci(a, b, method="bootstrap", resamples=10_001)
    flat = paired_ci(a, b)
    assert paired_ci(a[:, None], b) == flat and paired_ci(a, b[:, None]) == flat
    assert paired_ci(a.reshape(5, 6), b.reshape(6, 5)) == flat


def test_t_quantile_below_one_and_the_percentile_bootstrap():
    """Quantiles below 1 (the median of |T|: 0.6770 at 100 dof, tables), and the bootstrap is the
    percentile interval of the means of `resamples` draws with replacement from all n samples."""
    assert t_quantile(0.5, 100) == pytest.approx(0.6770, abs=1e-4)
    d = np.array([5.0, 0.3, -0.2, 0.1, 0.7, -1.1, 0.4, 0.05])  # one outlier: a draw without it looks different
    means = d[np.random.default_rng(0).integers(0, 8, size=(10_000, 8))].mean(axis=1)
    assert paired_ci(d, np.zeros(8), method="bootstrap")["ci95"] == pytest.approx(list(np.quantile(means, [0.025, 0.975])))


def test_bad_input_is_refused_by_name():
    with pytest.raises(MWMError, match="equally long"):
        paired_ci([1, 2, 3], [1, 2])
    with pytest.raises(MWMError, match="at least 2"):
        paired_ci([1], [2])
    with pytest.raises(MWMError, match="^paired_ci: the samples contain NaN"):
        paired_ci([1, float("nan")], [1, 2])
    with pytest.raises(MWMError, match="method"):
        paired_ci([1, 2], [1, 2], method="z")
    for level in (0.0, 1.0, 1.5):
        with pytest.raises(MWMError, match="level"):
            t_quantile(level, 3)
    for dof in (0, 2.5):
        with pytest.raises(MWMError, match="dof"):
            t_quantile(0.95, dof)


def test_wilson_textbook_values_and_bad_counts():
    lo, hi = wilson(8, 10)
    assert (lo, hi) == pytest.approx((0.4902, 0.9433), abs=1e-4)  # textbook value for 8/10
    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == pytest.approx(1.0)
    with pytest.raises(MWMError):
        wilson(1, 0)
    with pytest.raises(MWMError):
        wilson(6, 5)


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 500).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_contains_the_rate_and_narrows(sn):
    s, n = sn
    lo, hi = wilson(s, n)
    assert 0.0 <= lo <= s / n <= hi <= 1.0
    lo4, hi4 = wilson(4 * s, 4 * n)
    assert hi4 - lo4 < hi - lo


def test_mean_ci_is_mean_plus_minus_t_s_over_root_n():
    m = mean_ci([1.0, 2.0, 4.0])
    half = T_TABLE[2] * np.std([1.0, 2.0, 4.0], ddof=1) / math.sqrt(3)
    assert m["mean"] == pytest.approx(7 / 3) and m["n"] == 3
    np.testing.assert_allclose(m["ci95"], [7 / 3 - half, 7 / 3 + half], rtol=1e-7)
    assert mean_ci([5.0]) == {"mean": 5.0, "ci95": None, "n": 1, "se": None}  # one value has no spread
    d = paired_ci([1.0, 3.0, 2.0, 5.0], [0.5, 1.0, 1.5, 1.0])
    assert d["ci95"] == mean_ci([0.5, 2.0, 0.5, 4.0])["ci95"]
    with pytest.raises(MWMError, match="at least one"):
        mean_ci([])


def test_t_test_p_matches_the_t_table():
    from mwmjax.stats import t_test_p

    # t = 2.228 at 10 dof is the two-sided 5 % point of the t table; t = 3.169 the 1 % point
    for t, p in ((2.228, 0.05), (3.169, 0.01)):
        assert t_test_p({"method": "t", "n": 11, "diff": t * 0.5, "se": 0.5}) == pytest.approx(p, abs=2e-4)
    assert t_test_p({"method": "t", "n": 5, "diff": 0.3, "se": 0.0}) == 0.0
    assert t_test_p({"method": "t", "n": 5, "diff": 0.0, "se": 0.0}) == 1.0
    r = paired_ci([2, 4, 6, 8, 10], [1, 2, 2, 6, 4])
    assert (t_test_p(r) < 0.05) == (r["ci95"][0] > 0)  # the test and the interval agree
    with pytest.raises(MWMError, match="method 't'"):
        t_test_p({**r, "method": "bootstrap"})


def test_mcnemar_exact_on_known_tables():
    from mwmjax.stats import mcnemar

    # 4 or 5 discordant pairs all one way: the smallest p an exact test can give is 2 / 2**m
    assert mcnemar([1, 1, 1, 1, 0, 1], [0, 0, 0, 0, 0, 1])["p"] == pytest.approx(0.125)
    r = mcnemar([1] * 5 + [0] * 3, [0] * 5 + [0] * 3)
    assert (r["a_only"], r["b_only"], r["n"], r["p"]) == (5, 0, 8, pytest.approx(0.0625))
    # 3 against 11 discordant: 2·(1 + 14 + 91 + 364) / 2**14
    a = [1] * 3 + [0] * 11 + [1] * 6 + [0] * 4
    b = [0] * 3 + [1] * 11 + [1] * 6 + [0] * 4
    r = mcnemar(a, b)
    assert (r["a_only"], r["b_only"]) == (3, 11) and r["p"] == pytest.approx(940 / 16384)
    assert r["diff"] == pytest.approx(-8 / 24)
    assert mcnemar([1, 0], [1, 0])["p"] == 1.0 and mcnemar([1, 0, 1], [0, 1, 1])["p"] == 1.0
    with pytest.raises(MWMError, match="0/1"):
        mcnemar([0.5, 1], [1, 1])
    with pytest.raises(MWMError, match="equally long"):
        mcnemar([1, 0], [1])


@given(st.lists(st.integers(0, 1), min_size=1, max_size=40), st.integers(0, 2**31 - 1))
def test_mcnemar_is_symmetric_and_a_probability(a, seed):
    from mwmjax.stats import mcnemar

    b = np.random.default_rng(seed).integers(0, 2, len(a))
    r, s = mcnemar(a, b), mcnemar(b, a)
    assert r["p"] == s["p"] and 0.0 < r["p"] <= 1.0 and (r["a_only"], r["b_only"]) == (s["b_only"], s["a_only"])


def test_holm_on_a_known_family():
    from mwmjax.stats import holm

    # sorted 0.005·4 = 0.02, 0.01·3 = 0.03, 0.03·2 = 0.06, 0.04·1 = 0.04 -> raised to 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0]) and holm([0.02]) == [0.02] and holm([]) == []
    with pytest.raises(MWMError, match=r"\[0, 1\]"):
        holm([0.1, 1.5])


@given(st.lists(st.floats(0, 1), min_size=1, max_size=12))
def test_holm_never_lowers_a_p_value_and_keeps_their_order(ps):
    from mwmjax.stats import holm

    adj = holm(ps)
    assert all(q >= p - 1e-15 and q <= 1.0 for p, q in zip(ps, adj))
    for i in range(len(ps)):
        for j in range(len(ps)):
            if ps[i] < ps[j]:
                assert adj[i] <= adj[j] + 1e-15



@pytest.mark.parametrize("level", [1e-6, 1e-3, 0.01, 0.1, 0.5, 0.9, 0.95, 0.99, 0.999])
def test_t_quantile_matches_the_closed_forms_for_1_and_2_dof(level):
    """At 1 dof P(|T| <= t) = (2/π)·atan t and at 2 dof t/√(t² + 2), so the quantiles are tan(π·level/2)
    and level·√(2/(1 − level²)), at every level: small levels too (the bisection's stop is relative,
    so a quantile of 1.6e-6 is found to 1e-12 of itself, not to 1e-13 absolute)."""
    assert t_quantile(level, 1) == pytest.approx(math.tan(math.pi * level / 2), rel=1e-12)
    assert t_quantile(level, 2) == pytest.approx(level * math.sqrt(2 / (1 - level * level)), rel=1e-12)


def test_paired_ci_t_interval_at_other_levels():
    """`level` reaches the t-interval: mean ± t(level, n − 1)·se, t from the printed tables."""
    a = np.array([2.1, 3.4, 1.9, 4.0, 2.8, 3.3, 2.2, 3.9, 2.5, 3.1, 2.6])
    b = np.array([1.8, 2.9, 2.0, 3.1, 2.2, 3.4, 1.6, 3.0, 2.4, 2.3, 2.5])
    d = a - b
    se = d.std(ddof=1) / math.sqrt(11)
    for level, t in ((0.99, 3.1692727), (0.90, 1.8124611), (0.95, 2.2281389)):  # t(level, 10 dof)
        r = paired_ci(a, b, level=level)
        assert r["ci95"] == pytest.approx([d.mean() - t * se, d.mean() + t * se], abs=1e-6)
        assert r["diff"] == pytest.approx(d.mean()) and r["se"] == pytest.approx(se)


def test_values_are_read_as_float64_whatever_they_come_as():
    """float32 scores (what JAX metrics return) are averaged in float64: 1e8 + 1 − 1e8 is 1, not the
    float32 0; and exact numbers numpy converts (Fraction, Decimal, ints past int64) give the numbers of
    their float64 values, not an object array numpy cannot take the square root or finiteness of."""
    m = mean_ci(np.array([1e8, 1.0, -1e8], np.float32))
    assert m["mean"] == pytest.approx(1 / 3, rel=1e-12)
    assert m["se"] == pytest.approx(np.std([1e8, 1.0, -1e8], ddof=1) / math.sqrt(3), rel=1e-12)
    a, b = [Fraction(1, 3), Fraction(2, 3), Fraction(5, 4), Fraction(1, 2)], [0, Fraction(1, 6), Fraction(1, 2), 1]
    as_float = lambda xs: [float(x) for x in xs]  # noqa: E731
    assert mean_ci(a) == mean_ci(as_float(a))
    assert paired_ci(a, b) == paired_ci(as_float(a), as_float(b))
    big = [2**70 + 3, 2**70 - 5, 2**70 + 1]  # past int64: numpy makes these an object array
    assert paired_ci(big, [0, 0, 0]) == paired_ci(as_float(big), [0.0, 0.0, 0.0])
    assert holm([Fraction(1, 100), Decimal("0.04"), Fraction(3, 100)]) == holm([0.01, 0.04, 0.03])


def test_tables_and_views_count_as_their_values_in_c_order():
    """A (k, m) table, a transposed one or a strided view counts as its values flattened in C order, bit
    for bit (a report is reproduced from its numbers), for mean_ci, mcnemar and holm as for paired_ci."""
    for seed in range(5):
        x = np.random.default_rng(seed).normal(0.3, 0.1, (40, 25))
        for view in (x, x.T, x[:, ::2], np.asfortranarray(x)):
            assert mean_ci(view) == mean_ci(np.ascontiguousarray(view).reshape(-1))
    a = np.random.default_rng(5).integers(0, 2, 24)
    b = np.random.default_rng(6).integers(0, 2, 24)
    flat = mcnemar(a, b)
    assert mcnemar(a.reshape(4, 6), b) == flat and mcnemar(a, b.reshape(6, 4)) == flat
    assert mcnemar(a[:, None], b[None, :]) == flat
    p = np.random.default_rng(7).random(12)
    assert holm(p.reshape(3, 4)) == holm(p) and holm(p.reshape(4, 3).T) == holm(p.reshape(4, 3).T.reshape(-1))


def test_error_messages_say_what_is_wrong():
    """Each refusal is an MWMError with its full message (wilson(0, 0) is refused for n, not left to
    divide 0 by 0)."""
    with pytest.raises(MWMError, match="^mean_ci needs at least one value$"):
        mean_ci([])
    for s, n in ((0, 0), (1, 0), (0, -3)):
        with pytest.raises(MWMError, match="^wilson needs n >= 1 episodes$"):
            wilson(s, n)
    with pytest.raises(MWMError, match=r"^successes must be in \[0, n=5\], got 6$"):
        wilson(6, 5)
    with pytest.raises(MWMError, match=r"^successes must be in \[0, n=5\], got -1$"):
        wilson(-1, 5)
    with pytest.raises(MWMError, match="^t_test_p needs a paired_ci result of method 't'$"):
        t_test_p({"method": "bootstrap", "n": 5, "diff": 0.1, "se": 0.1})
    with pytest.raises(MWMError, match=r"^mcnemar needs 0/1 \(or boolean\) outcomes$"):
        mcnemar([0, 2], [1, 1])


def test_wilson_is_the_score_interval_and_stays_in_0_1():
    """The bounds are the roots in p of (p̂ − p)² = z²·p(1 − p)/n (the score test inverted), computed here
    from the quadratic; and round-off never takes them outside [0, 1]: the closed form's upper bound
    rounds to 1 + 2^-52 for 105 of 107 at z = 1e8 and for n − 1 of n ≈ 7e15 at 1.96, its lower bound to
    −1e-16 for 2 of 107 at z = 1e8."""
    for s, n, z in ((8, 10, 1.96), (1, 10, 1.96), (37, 200, 2.576), (3, 7, 1.0), (150, 151, 3.29), (0, 10, 1.96)):
        p = s / n
        qa, qb, qc = 1 + z * z / n, 2 * p + z * z / n, p * p  # qa·p² − qb·p + qc = 0
        hi = (qb + math.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)
        assert wilson(s, n, z) == pytest.approx((qc / (qa * hi), hi), rel=1e-12, abs=1e-15)
    for s, n, z in ((105, 107, 1e8), (7050398349270402, 7050398349270403, 1.96), (2, 107, 1e8)):
        lo, hi = wilson(s, n, z)
        assert 0.0 <= lo <= s / n <= hi <= 1.0


def test_holm_refuses_anything_but_p_values():
    for bad in ([0.1, float("nan")], [-0.1, 0.5], [0.2, -1e-300], [float("inf")], [float("-inf"), 0.5], [0.1, 1.5]):
        with pytest.raises(MWMError, match=r"^holm needs p-values in \[0, 1\]"):
            holm(bad)
    assert holm([0.0, 1.0]) == [0.0, 1.0]  # the ends are p-values


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=12), st.sampled_from([0.01, 0.05, 0.1, 0.5]))
def test_holm_is_the_step_down_procedure(ps, alpha):
    """Holm's procedure: walk the p-values from the smallest, rejecting the i-th (1-based) while
    p_(i)·(m − i + 1) <= α, and stop at the first that is not rejected. The adjusted p-values are the
    smallest α that reject each hypothesis: adjusted <= α exactly for the ones the walk rejects."""
    m, rejected = len(ps), set()
    for i, j in enumerate(sorted(range(m), key=lambda j: ps[j])):
        if ps[j] * (m - i) > alpha:
            break
        rejected.add(j)
    assert {j for j, q in enumerate(holm(ps)) if q <= alpha} == rejected


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 30), st.integers(0, 30), st.integers(0, 10))
def test_mcnemar_is_the_exact_two_sided_binomial_test(a_only, b_only, ties):
    """p is the probability, under Binomial(a_only + b_only, 1/2), of a split no more likely than the one
    seen (the two-sided exact test), here summed exactly with math.comb."""
    m, k = a_only + b_only, min(a_only, b_only)
    assume(m + ties > 0)
    a = [1] * a_only + [0] * b_only + [1] * ties
    b = [0] * a_only + [1] * b_only + [1] * ties
    want = Fraction(sum(math.comb(m, i) for i in range(m + 1) if math.comb(m, i) <= math.comb(m, k)), 2**m)
    r = mcnemar(a, b)
    assert r["p"] == pytest.approx(float(want), rel=1e-12)
    assert (r["a_only"], r["b_only"], r["n"]) == (a_only, b_only, m + ties)


def test_t_test_p_stays_a_probability_for_huge_t():
    """At a large t the central probability's series rounds a hair past 1 (at t = 16.7 with 31
    degrees of freedom 1 − it is −2.2e-16); the p-value is clipped to [0, 1], as holm requires."""
    from mwmjax.stats import _t_central_prob, holm, t_test_p

    ts = [0.05 * i for i in range(1, 4000)]
    assert min(1.0 - _t_central_prob(t, 31) for t in ts) < 0  # what the clip is for
    ps = [t_test_p({"method": "t", "n": 32, "diff": t, "se": 1.0}) for t in ts]
    assert all(0.0 <= p <= 1.0 for p in ps) and ps[0] > 0.9 and ps[-1] == 0.0
    holm(ps)


def test_mcnemar_with_thousands_of_discordant_pairs():
    """The exact tail stays exact past the float range of 2**m (m >= 1024): 600 against 500
    discordant pairs gives the normal approximation's p to within its own error, a tie p = 1."""
    a = np.r_[np.ones(600), np.zeros(500), np.ones(50)]
    b = np.r_[np.zeros(600), np.ones(500), np.ones(50)]
    r = mcnemar(a, b)
    assert (r["a_only"], r["b_only"], r["n"]) == (600, 500, 1150)
    z = (600 - 500 - 1) / math.sqrt(1100)  # continuity-corrected normal approximation
    assert r["p"] == pytest.approx(math.erfc(z / math.sqrt(2)), rel=0.02) and 0.002 < r["p"] < 0.004
    assert mcnemar(np.r_[np.ones(700), np.zeros(700)], np.r_[np.zeros(700), np.ones(700)])["p"] == 1.0
