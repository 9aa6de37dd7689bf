"""The demo's claim logic on constructed numbers: each decision rule, its boundaries and its
inconclusive case. The rules, as `mwmjax.demo.claims` states them:

- every comparison is paired: d_i = a_i − b_i over the same samples, mean and 95 % t-interval
  (mwmjax.stats.paired_ci);
- "better" holds when the interval lies wholly on a's side of 0 (below for LPIPS, above for
  PSNR and success), does not hold when wholly on the other side, else inconclusive;
- "no worse" (LPIPS, margin δ): holds when the interval's upper end is below δ, does not hold
  when its lower end is above δ, else inconclusive;
- navigation success: an exact McNemar test on the discordant episodes (p < 0.05, by their side);
- speed: the paired 95 % interval of the per-call time ratio wholly above 0.8 · 25 / K;
- Holm's correction over every claim with a p-value gives `verdict_holm` beside the raw verdict.

Per-sample vectors are built as base + shift + spread·(−1, 0, +1, …) so the interval is known by
hand: mean = shift, half-width = t(0.95, n−1)·sd/√n.
"""

import math

import numpy as np
import pytest

from mwmjax import stats
from mwmjax.demo.claims import (
    B5,
    B25,
    COPY,
    M5,
    NONINFERIORITY_MARGIN,
    claims,
    decide,
    decide_outcomes,
    decide_speedup,
    mwm_row,
    stage1_row,
    with_holm,
)
from mwmjax.demo.report import report_markdown

N = 9  # pairs per comparison
PATTERN = np.array([-1.0, 0.0, 1.0] * 3)  # mean 0, sd (ddof 1) = sqrt(6/8)
HALF = stats.t_quantile(0.95, N - 1) * math.sqrt(6 / 8) / math.sqrt(N)  # the interval's half-width at spread 1


def _vals(level: float, shift: float = 0.0, spread: float = 0.0) -> list[float]:
    return list(level + shift + spread * PATTERN)


def _row(lpips: dict, psnr: dict | None = None, nav: dict | None = None) -> dict:
    r = {"lpips_values": lpips, "psnr_values": psnr or {h: _vals(20.0) for h in lpips}}
    if nav:
        r.update(nav)
    return r


def _rows(lp: dict, psnr: dict | None = None, nav: dict | None = None) -> dict:
    """lp: {row: {horizon: values}}; missing rows get LPIPS 0.5 everywhere."""
    hs = sorted({h for v in lp.values() for h in v}, key=lambda h: float(h[:-1]))
    out = {}
    for name in (COPY, B5, B25, M5):
        values = {h: lp.get(name, {}).get(h, _vals(0.5)) for h in hs}
        out[name] = _row(values, (psnr or {}).get(name), (nav or {}).get(name))
    return out


def _find(claims: list[dict], *words) -> dict:
    hits = [c for c in claims if all(w in c["claim"] for w in words)]
    assert len(hits) == 1, (words, [c["claim"] for c in claims])
    return hits[0]


# ---------------------------------------------------------------------------- decide()
@pytest.mark.parametrize("shift,spread,lower,want", [
    (-0.25, 0.1, True, "holds"),  # interval [−0.25 ± 0.1·HALF] below 0
    (+0.25, 0.1, True, "does not hold"),
    (-0.05, 1.0, True, "inconclusive"),  # contains 0
    (+0.25, 0.1, False, "holds"),  # higher is better: the mirror image
    (-0.25, 0.1, False, "does not hold"),
    (0.0, 0.0, True, "inconclusive"),  # identical samples: no difference
])
def test_decide_better(shift, spread, lower, want):
    d = decide(_vals(0.5, shift, spread), _vals(0.5), lower_is_better=lower)
    assert d["verdict"] == want and d["n"] == N
    assert d["diff"] == pytest.approx(shift, abs=1e-12)
    np.testing.assert_allclose(d["ci95"], [shift - spread * HALF, shift + spread * HALF], atol=1e-12)


def test_decide_boundary_just_inside_and_outside():
    """Upper end of the interval just below / just above 0."""
    spread = 0.1
    for eps, want in ((1e-9, "holds"), (-1e-9, "inconclusive")):
        shift = -(spread * HALF) - eps
        assert decide(_vals(0.5, shift, spread), _vals(0.5))["verdict"] == want


@pytest.mark.parametrize("hi_end,lo_end,want", [
    (0.5, None, "holds"),  # upper end at half the margin
    (1.5, None, "inconclusive"),  # upper end beyond the margin, lower end below it
    (None, 1.5, "does not hold"),  # the whole interval beyond the margin
])
def test_decide_no_worse_against_the_margin(hi_end, lo_end, want):
    m, spread = NONINFERIORITY_MARGIN, NONINFERIORITY_MARGIN
    shift = hi_end * m - spread * HALF if hi_end is not None else lo_end * m + spread * HALF
    d = decide(_vals(0.5, shift, spread), _vals(0.5), kind="no worse", margin=m)
    assert d["verdict"] == want


def test_decide_rejects_an_unknown_kind():
    with pytest.raises(Exception, match="kind"):
        decide(_vals(0.5), _vals(0.5), kind="similar")


# ---------------------------------------------------------------------------- claims()
B2, M2 = stage1_row(2), mwm_row(2)


def _rows(lp: dict, psnr: dict | None = None, nav: dict | None = None, names=(COPY, B5, B25, M5)) -> dict:
    """lp: {row: {horizon: values}}; missing rows get LPIPS 0.5 everywhere."""
    hs = sorted({h for v in lp.values() for h in v}, key=lambda h: float(h[:-1]))
    out = {}
    for name in names:
        values = {h: lp.get(name, {}).get(h, _vals(0.5)) for h in hs}
        out[name] = _row(values, (psnr or {}).get(name), (nav or {}).get(name))
    return out


def test_copy_last_frame_claims_compare_with_the_copy_row_in_both_metrics():
    """Stage I DDIM 25 beats the copy on LPIPS at 1 s but not on PSNR; MWM is worse on LPIPS at 4 s."""
    lp = {COPY: {"1s": _vals(0.3), "4s": _vals(0.4)},
          B25: {"1s": _vals(0.3, -0.1, 0.01), "4s": _vals(0.4, -0.1, 0.01)},
          M5: {"1s": _vals(0.3, -0.1, 0.01), "4s": _vals(0.4, +0.1, 0.01)}}
    psnr = {COPY: {"1s": _vals(16.0), "4s": _vals(15.0)},
            B25: {"1s": _vals(16.0, -1.0, 0.1), "4s": _vals(15.0, +1.0, 0.1)},
            M5: {"1s": _vals(16.0, +1.0, 0.1), "4s": _vals(15.0, +1.0, 0.1)}}
    out = claims(_rows(lp, psnr))
    assert len(out) == 8 + 8  # 2 rows × 2 horizons × 2 metrics, the 4 few-step claims at each horizon; no planning
    assert _find(out, B25, "copying", "at 1 s", "LPIPS")["verdict"] == "holds"
    assert _find(out, B25, "copying", "at 1 s", "PSNR")["verdict"] == "does not hold"
    assert _find(out, B25, "copying", "at 4 s", "PSNR")["verdict"] == "holds"
    assert _find(out, M5, "copying", "at 4 s", "LPIPS")["verdict"] == "does not hold"
    c = _find(out, M5, "copying", "at 1 s", "PSNR")
    assert c["verdict"] == "holds" and c["diff"] == pytest.approx(1.0) and c["n"] == N and c["test"] == "paired t"


def test_far_horizon_claims_pick_the_right_pairs():
    """The few-step gap is Stage I 25 vs Stage I 5; 'improves' is MWM 5 vs Stage I 5; 'no worse'
    and 'better' are MWM 5 vs Stage I 25, against the margin and against 0."""
    lp = {B5: {"8s": _vals(0.6)}, B25: {"8s": _vals(0.45)}, M5: {"8s": _vals(0.455, 0.0, 0.0001)}}
    out = claims(_rows(lp))
    gap = _find(out, "few-step gap", "at 8 s")
    assert gap["verdict"] == "holds" and gap["diff"] == pytest.approx(-0.15)
    imp = _find(out, "improves", "8-s rollout")
    assert imp["verdict"] == "holds" and imp["diff"] == pytest.approx(-0.145)
    nw = _find(out, "at least as good", "at 8 s")
    assert nw["verdict"] == "holds" and nw["diff"] == pytest.approx(0.005)  # within the 0.01 margin
    assert _find(out, "is better than the 25-step baseline", "at 8 s")["verdict"] == "does not hold"
    lp[M5]["8s"] = _vals(0.5)
    assert _find(claims(_rows(lp)), "at least as good")["verdict"] == "does not hold"


def test_each_step_count_with_both_rows_gets_its_claims_the_papers_five_first():
    hs = ("1s", "8s")
    lp = {name: {h: _vals(0.5) for h in hs} for name in (COPY, B5, B25, M5, B2, M2)}
    lp[B2]["8s"] = _vals(0.7)
    lp[M2]["8s"] = _vals(0.55, 0.0, 0.001)
    out = claims(_rows(lp, names=(COPY, B5, B25, M5, B2, M2)))
    words = [c["claim"] for c in out if "copying" not in c["claim"]]
    assert words[:8] == [w.format(h=h) for h in (1, 8) for w in (
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at {h} s (LPIPS)",
        "post-training improves {h}-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at {h} s (LPIPS, margin 0.01)",
        "5-step MWM is better than the 25-step baseline at {h} s (LPIPS)")]
    assert words[8:] == [w.format(h=h) for h in (1, 8) for w in (
        "the few-step gap: Stage I is better with 25 DDIM steps than with 2 at {h} s (LPIPS)",
        "post-training improves {h}-s rollout LPIPS at 2 DDIM steps",
        "2-step MWM is at least as good as the 25-step baseline at {h} s (LPIPS, margin 0.01)",
        "2-step MWM is better than the 25-step baseline at {h} s (LPIPS)")]
    assert _find(out, "with 2 at 8 s")["verdict"] == "holds" and _find(out, "improves 8-s", "at 2")["diff"] == pytest.approx(-0.15)
    assert {c["claim"].split(" predicts")[0] for c in out if "copying" in c["claim"]} == {B25, M5, M2}
    # a step count without its MWM row gives no few-step claims
    rows = _rows(lp, names=(COPY, B5, B25, M5, B2))
    assert not [c for c in claims(rows) if "with 2 at" in c["claim"]]


def _nav(calls_b25=(400.0,) * 5, calls_m5=(100.0,) * 5, succ_m5=None, succ_b5=None):
    def mode(succ):
        return {"success_values": list(succ), "ne_values": [1.0 - v for v in succ]}
    succ_m5 = [1.0] * N if succ_m5 is None else succ_m5
    succ_b5 = [0.0] * N if succ_b5 is None else succ_b5
    return {M5: {"plan_call_ms": list(calls_m5), **{m: mode(succ_m5) for m in ("open", "closed")}},
            B5: {"plan_call_ms": [100.0] * len(calls_m5), **{m: mode(succ_b5) for m in ("open", "closed")}},
            B25: {"plan_call_ms": list(calls_b25)}}  # planned (for its speed), not navigated


@pytest.mark.parametrize("calls_b25,want", [
    ((400.0, 440.0, 480.0, 420.0, 460.0), "holds"),  # ×4.4 [×4.1, ×4.7]: wholly above ×4
    ((380.0, 400.0, 420.0, 390.0, 410.0), "inconclusive"),  # ×4.0, the interval straddles ×4
    ((200.0, 210.0, 190.0, 205.0, 195.0), "does not hold"),  # ×2
    ((900.0,), "inconclusive"),  # one call: no interval
])
def test_speed_claim_pairs_the_calls_against_4x(calls_b25, want):
    calls_m5 = (100.0,) * len(calls_b25)
    c = _find(claims(_rows({B25: {"1s": _vals(0.5)}}, nav=_nav(calls_b25, calls_m5))), "faster")
    assert c["claim"] == "5-step MWM plans at least 4x faster than the 25-step baseline"
    assert c["verdict"] == want and c["n"] == len(calls_b25)
    assert c["ratio"] == pytest.approx(math.exp(np.mean(np.log(np.asarray(calls_b25) / 100.0))))
    if len(calls_b25) > 1:
        r = np.log(np.asarray(calls_b25) / 100.0)
        half = stats.t_quantile(0.95, len(r) - 1) * np.std(r, ddof=1) / math.sqrt(len(r))
        np.testing.assert_allclose(c["ratio_ci95"], np.exp([r.mean() - half, r.mean() + half]), rtol=1e-9)
    else:
        assert c["p"] is None and c["ratio_ci95"] is None and c["verdict_holm"] == "inconclusive"


def test_decide_speedup_needs_the_same_calls():
    with pytest.raises(Exception, match="pairs"):
        decide_speedup([1.0, 2.0], [4.0], 4.0)


@pytest.mark.parametrize("succ_m5,succ_b5,want,p", [
    ([1.0] * N, [0.0] * N, "holds", 2 * 0.5**9),
    ([0.0] * N, [1.0] * N, "does not hold", 2 * 0.5**9),
    ([1, 1, 1, 1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0, 0, 0], "inconclusive", 2 * 0.5**5),  # 5 one way: p 0.0625
    ([1, 0, 1, 0, 1, 0, 1, 0, 1], [0, 1, 0, 1, 0, 1, 0, 1, 1], "inconclusive", 1.0),  # 4 vs 4 discordant
    ([1, 1, 1, 1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 1, 0, 0, 0], "inconclusive", 1.0),  # the same episodes
])
def test_success_claims_are_an_exact_mcnemar_test(succ_m5, succ_b5, want, p):
    """With 5 discordant episodes all one way a paired t-interval would say "holds"; the exact test
    gives p = 0.0625 and decides nothing."""
    out = claims(_rows({B25: {"1s": _vals(0.5)}}, nav=_nav(succ_m5=succ_m5, succ_b5=succ_b5)))
    for mode in ("open", "closed"):
        c = _find(out, "planning success", f"({mode} loop)")
        assert c["verdict"] == want and c["n"] == N and c["test"] == "McNemar exact"
        assert c["p"] == pytest.approx(p) and c["diff"] == pytest.approx(np.mean(succ_m5) - np.mean(succ_b5))
        ne = _find(out, "closer to the goal", f"({mode} loop")
        assert ne["diff"] == pytest.approx(np.mean(succ_b5) - np.mean(succ_m5))  # NE here is 1 − success
    assert decide_outcomes(succ_m5, succ_b5)["verdict"] == want


def test_holm_over_the_family_gives_the_adjusted_verdicts():
    """Three claims with p = 0.01, 0.02 and 0.04 (all on their claim's side): Holm multiplies by
    3, 2 and 1 and keeps the order, so 0.03, 0.04, 0.04: all hold at 5 %; a fourth with p = 0.5
    makes them 0.04, 0.06, 0.08, 0.5 and only the first holds. The side decides the direction."""
    fam = [{"claim": c, "p": p, "side": s} for c, p, s in (("a", 0.01, 1), ("b", 0.02, -1), ("c", 0.04, 1))]
    out = with_holm(fam)
    assert [c["p_holm"] for c in out] == pytest.approx([0.03, 0.04, 0.04])
    assert [c["verdict_holm"] for c in out] == ["holds", "does not hold", "holds"]
    out = with_holm(fam + [{"claim": "d", "p": 0.5, "side": 1}, {"claim": "no p", "p": None, "side": 1}])
    assert [c["p_holm"] for c in out[:4]] == pytest.approx([0.04, 0.06, 0.08, 0.5])
    assert [c["verdict_holm"] for c in out] == ["holds", "inconclusive", "inconclusive", "inconclusive", "inconclusive"]
    assert out[4]["p_holm"] is None


def test_every_claim_carries_its_raw_and_holm_verdicts():
    hs = ("1s", "16s")
    lp = {name: {h: _vals(0.5, 0.0, 0.01) for h in hs} for name in (COPY, B5, B25, M5)}
    lp[M5]["16s"] = _vals(0.3, 0.0, 0.01)
    out = claims(_rows(lp, nav=_nav()))
    for c in out:
        assert {"verdict", "verdict_holm", "p", "p_holm", "n", "test"} <= set(c)
        assert c["verdict_holm"] == "inconclusive" or c["verdict_holm"] == c["verdict"]  # Holm only ever withdraws
    assert _find(out, "improves 16-s")["verdict_holm"] == "holds"
    p = [c["p"] for c in out if c["p"] is not None]
    assert [c["p_holm"] for c in out if c["p"] is not None] == pytest.approx(stats.holm(p))


def test_verdicts_and_intervals_are_reported_as_found():
    out = claims(_rows({B5: {"8s": _vals(0.6)}, B25: {"1s": _vals(0.5), "8s": _vals(0.45)}}, nav=_nav()))
    res = {"rows": {}, "settings": {"rollout_samples": 1, "plan_samples": 1, "nav_episodes": 1, "seed": 0, "horizons": [1],
                                    "success_radius": 0.5, "replan_every": 1},
           "cem": {"num_samples": 1, "repeats": 1, "iterations": 1, "topk": 1, "len_traj": 8},
           "mode": "test", "world_seed": 0, "seconds": 1.0, "device": "cpu", "claims": out, "figures": [],
           "models": "-"}
    text = report_markdown(res)
    for c in out:
        assert f"**{c['verdict']}** → **{c['verdict_holm']}**: {c['claim']}" in text
        if "ci95" in c:
            assert f"[{c['ci95'][0]:+.4f}, {c['ci95'][1]:+.4f}], n = {c['n']}" in text
        if c["p"] is not None:
            assert f"p = {c['p']:.2g}, Holm p = {c['p_holm']:.2g}" in text


def test_the_claims_as_worded():
    """The report's (and README's) sentences, in order."""
    hs = ("1s", "4s")
    lp = {name: {h: _vals(0.5) for h in hs} for name in (B5, B25, M5, COPY)}
    got = [c["claim"] for c in claims(_rows(lp, nav={**_nav(), M5: {**_nav()[M5], "ate_values": [1.0] * N},
                                                   B5: {**_nav()[B5], "ate_values": [1.0] * N}}))]
    copy = [f"{name} predicts better than copying the last frame at {h} s ({m})"
            for name in (B25, M5) for h in (1, 4) for m in ("LPIPS", "PSNR")]
    assert got == copy + [w.format(h=h) for h in (1, 4) for w in (
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at {h} s (LPIPS)",
        "post-training improves {h}-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at {h} s (LPIPS, margin 0.01)",
        "5-step MWM is better than the 25-step baseline at {h} s (LPIPS)")] + [
        "5-step MWM plans at least 4x faster than the 25-step baseline",
        "5-step MWM plans closer to the true path than Stage I DDIM 5 (ATE)",
        "planning success follows (open loop): 5-step MWM succeeds more often than Stage I DDIM 5",
        "5-step MWM ends closer to the goal than Stage I DDIM 5 (open loop, navigation error)",
        "planning success follows (closed loop): 5-step MWM succeeds more often than Stage I DDIM 5",
        "5-step MWM ends closer to the goal than Stage I DDIM 5 (closed loop, navigation error)",
    ]


def test_decide_defaults_and_the_margin_itself():
    """"no worse" without a margin means margin 0; an interval that ends exactly at the margin
    decides nothing (constant differences: the interval is the point 0.5)."""
    a, b = [1.0] * N, [0.5] * N
    assert decide(a, b, kind="no worse")["verdict"] == "does not hold"
    assert decide(a, b, kind="no worse", margin=0.75)["verdict"] == "holds"
    assert decide(a, b, kind="no worse", margin=0.5)["verdict"] == "inconclusive"


def test_two_digit_horizons_are_named_whole():
    hs = ("1s", "4s", "16s")
    lp = {name: {h: _vals(0.5) for h in hs} for name in (B5, B25, M5, COPY)}
    got = [c["claim"] for c in claims(_rows(lp))]
    for name in (B25, M5):
        for metric in ("LPIPS", "PSNR"):
            assert f"{name} predicts better than copying the last frame at 16 s ({metric})" in got
    assert got[-4:] == [
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at 16 s (LPIPS)",
        "post-training improves 16-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 16 s (LPIPS, margin 0.01)",
        "5-step MWM is better than the 25-step baseline at 16 s (LPIPS)",
    ]


@pytest.mark.parametrize("lacking", [B5, B25, M5, COPY])
def test_a_horizon_a_compared_row_lacks_gives_no_claim(lacking):
    """Each comparison is made at the horizons all its rows have: a row without 2 s takes the
    2-s claims it is part of away (not a KeyError), and leaves the others."""
    lp = {name: {h: _vals(0.5) for h in ("1s", "2s")} for name in (B5, B25, M5, COPY)}
    rows = _rows(lp)
    del rows[lacking]["lpips_values"]["2s"]
    got = [c["claim"] for c in claims(rows)]
    at2 = [c for c in got if " 2 s " in c or "2-s" in c]
    copy2 = [c for c in at2 if "copying" in c]
    few2 = [c for c in at2 if "copying" not in c]
    uses_copy = {COPY: (B25, M5), B25: (B25,), M5: (M5,), B5: ()}[lacking]
    assert sorted({c.split(" predicts")[0] for c in copy2}) == sorted({B25, M5} - set(uses_copy))
    assert len(few2) == (0 if lacking in (B5, B25, M5) else 4)
    assert len([c for c in got if " 1 s " in c or "1-s" in c]) == 4 + 4  # every 1-s claim stays


def test_the_ate_claim_needs_both_rows_ate():
    ate = {M5: {"ate_values": _vals(1.0)}, B5: {"ate_values": _vals(1.5)}}
    assert [c["claim"] for c in claims(_rows({B25: {"1s": _vals(0.5)}}, nav=ate)) if "ATE" in c["claim"]] == [
        "5-step MWM plans closer to the true path than Stage I DDIM 5 (ATE)"]
    for drop in (M5, B5):
        partial = {k: v for k, v in ate.items() if k != drop}
        assert not [c for c in claims(_rows({B25: {"1s": _vals(0.5)}}, nav=partial)) if "ATE" in c["claim"]]


def test_no_worse_p_and_side_are_measured_from_the_margin():
    """p tests mean(a − b) = margin, in float64 whatever a's dtype; side says whether the mean
    difference lies below the margin (the claim's side), even when it is above 0."""
    b = np.full(N, 0.5)
    a = np.asarray(b + 0.004 + 0.002 * PATTERN, np.float32)  # mean difference 0.004: above 0, below the margin
    d = decide(a, b, kind="no worse", margin=NONINFERIORITY_MARGIN)
    want = stats.t_test_p(stats.paired_ci(np.asarray(a, np.float64) - NONINFERIORITY_MARGIN, b))
    assert d["p"] == want and d["p"] < 0.05 and d["side"] == 1
    at_margin = decide(b + NONINFERIORITY_MARGIN + 0.002 * PATTERN, b, kind="no worse", margin=NONINFERIORITY_MARGIN)
    assert at_margin["p"] == pytest.approx(1.0)  # the mean difference is the margin (to rounding)


def test_speed_planning_and_success_claims_need_both_rows():
    """A row that was not planned or navigated gives no speed, ATE or success claim (not a KeyError)."""
    nav = _nav()
    for drop in (B25, M5):
        partial = {k: ({kk: vv for kk, vv in v.items() if kk != "plan_call_ms"} if k == drop else v) for k, v in nav.items()}
        assert not [c for c in claims(_rows({B25: {"1s": _vals(0.5)}}, nav=partial)) if "faster" in c["claim"]]
    for drop in (B5, M5):
        partial = {k: ({kk: vv for kk, vv in v.items() if kk not in ("open", "closed")} if k == drop else v)
                   for k, v in nav.items()}
        got = claims(_rows({B25: {"1s": _vals(0.5)}}, nav=partial))
        assert not [c for c in got if "success" in c["claim"] or "ATE" in c["claim"] or "goal" in c["claim"]]
