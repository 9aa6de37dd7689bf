"""Confidence intervals, and the verdict a claim gets from a paired comparison: the mean
per-sample difference of two methods with its interval.

Every row of an evaluation is scored on the same samples with the same noise, so two rows are
compared by their per-sample differences d_i = a_i − b_i, never by whether two separate intervals
overlap (which throws away the pairing and is far less powerful).

- `t_quantile(level, dof)`: the two-sided Student-t critical value, exact for integer degrees of
  freedom (Abramowitz & Stegun 26.7.3/26.7.4 closed forms, inverted by bisection); host NumPy.
- `mean_ci(values)`: the mean and its t-interval mean ± t·s/√n (over seeds, samples, pairs).
- `wilson(successes, n)`: the Wilson score interval of a success rate.
- `paired_ci(a, b)`: mean(a − b), its 95 % interval by the paired t-interval (`mean_ci` of the
  differences, default) or a seeded percentile bootstrap, and n.
- `verdict(ci, lower_is_better)`: "holds" when the whole interval says a is better than b,
  "does not hold" when the whole interval says it is worse, "inconclusive" when it contains 0.
- `t_test_p(ci)`: the two-sided p-value of the paired t-test behind a t-interval.
- `mcnemar(a, b)`: the exact McNemar test for paired 0/1 outcomes (success of two planners on
  the same episodes): only the discordant pairs carry information, and under "no difference" each
  falls either way with probability 1/2, so the p-value is an exact binomial tail.
- `holm(p)`: Holm's step-down adjustment of a family of p-values (controls the chance of any false
  claim in the family at α, with no assumption on how the tests depend on each other).
"""

from __future__ import annotations

import fractions
import math

import numpy as np

from mwmjax.errors import MWMError

METHODS = ("t", "bootstrap")
VERDICTS = ("holds", "does not hold", "inconclusive")


def _t_central_prob(t: float, dof: int) -> float:
    """P(|T| <= t) for Student's t with integer dof >= 1 (A&S 26.7.3 / 26.7.4)."""
    th = math.atan(t / math.sqrt(dof))
    s, c = math.sin(th), math.cos(th)
    if dof == 1:
        return 2.0 * th / math.pi
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for k in range(2, dof - 1, 2):  # 1 + c²/2 + 1·3 c⁴/(2·4) + …
            term *= c * c * (k - 1) / k
            total += term
        return s * total
    term, total = c, c
    for k in range(3, dof - 1, 2):  # c + 2/3 c³ + 2·4/(3·5) c⁵ + …
        term *= c * c * (k - 1) / k
        total += term
    return 2.0 / math.pi * (th + s * total)


def t_quantile(level: float, dof: int) -> float:
    """The t with P(|T| <= t) = level, e.g. t_quantile(0.95, 63) = 1.998 (two-sided 95 %)."""
    if not 0.0 < level < 1.0:
        raise MWMError(f"confidence level must lie in (0, 1), got {level}")
    if int(dof) != dof or dof < 1:
        raise MWMError(f"t_quantile needs an integer dof >= 1, got {dof}")
    lo, hi = 0.0, 1.0
    while _t_central_prob(hi, int(dof)) < level:
        hi *= 2.0
    for _ in range(200):  # bisection to float64 resolution
        mid = 0.5 * (lo + hi)
        if _t_central_prob(mid, int(dof)) < level:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def mean_ci(values, level: float = 0.95) -> dict:
    """Mean of values (n,) and its `level` Student-t interval mean ± t·s/√n, s the sample
    standard deviation (ddof 1). Returns {"mean", "ci95": [lo, hi], "n", "se": s/√n}; with
    n = 1 there is no spread to estimate, and ci95 and se are None."""
    v = np.asarray(values, np.float64).reshape(-1)
    n = int(v.size)
    if n < 1:
        raise MWMError("mean_ci needs at least one value")
    mean = float(v.mean())
    if n == 1:
        return {"mean": mean, "ci95": None, "n": 1, "se": None}
    se = float(v.std(ddof=1) / math.sqrt(n))
    half = t_quantile(level, n - 1) * se
    return {"mean": mean, "ci95": [mean - half, mean + half], "n": n, "se": se}


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate successes / n (z = 1.96: 95 %)."""
    if n <= 0:
        raise MWMError("wilson needs n >= 1 episodes")
    if not 0 <= successes <= n:
        raise MWMError(f"successes must be in [0, n={n}], got {successes}")
    phat = successes / n
    denom = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact bounds, free of round-off
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def paired_ci(a, b, *, level: float = 0.95, method: str = "t", resamples: int = 10_000, seed: int = 0) -> dict:
    """Mean of the paired differences a − b and its confidence interval.

    a, b: (n,) per-sample values of two methods on the same samples (n >= 2).
    Returns {"diff", "ci95": [lo, hi], "n", "se", "method"} (ci95 holds the `level` interval;
    the key keeps its name so reports read the same whatever the level)."""
    if method not in METHODS:
        raise MWMError(f"paired_ci method must be one of {METHODS}, got {method!r}")
    a, b = np.asarray(a, np.float64).reshape(-1), np.asarray(b, np.float64).reshape(-1)
    if a.shape != b.shape:
        raise MWMError(f"paired_ci needs two equally long sample vectors, got {a.shape} and {b.shape}")
    d = a - b
    n = int(d.size)
    if n < 2:
        raise MWMError(f"paired_ci needs at least 2 paired samples, got {n}")
    if not np.all(np.isfinite(d)):
        raise MWMError("paired_ci: the samples contain NaN or infinite values")
    m = mean_ci(d, level)
    if method == "t":
        lo, hi = m["ci95"]
    else:
        rng = np.random.default_rng(seed)
        means = d[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
        lo, hi = (float(q) for q in np.quantile(means, [(1 - level) / 2, (1 + level) / 2]))
    return {"diff": m["mean"], "ci95": [float(lo), float(hi)], "n": n, "se": m["se"], "method": method}


def verdict(ci: dict, lower_is_better: bool = True) -> str:
    """The verdict on "a is better than b" from `paired_ci(a, b)`.

    lower_is_better (LPIPS, errors): holds when the interval lies below 0, does not hold when it
    lies above 0; higher_is_better (PSNR, success): the mirror image. An interval that contains
    0 is inconclusive: the samples cannot tell the two apart."""
    lo, hi = ci["ci95"]
    better, worse = (hi < 0, lo > 0) if lower_is_better else (lo > 0, hi < 0)
    return "holds" if better else ("does not hold" if worse else "inconclusive")


def t_test_p(ci: dict) -> float:
    """Two-sided p-value of "mean difference = 0" for a `paired_ci(..., method="t")` result."""
    if ci.get("method") != "t":
        raise MWMError("t_test_p needs a paired_ci result of method 't'")
    n, mean, se = ci["n"], ci["diff"], ci["se"]
    if se == 0.0:  # every difference equal: certain unless they are all 0
        return 0.0 if mean != 0.0 else 1.0
    # the central probability's series can round a hair past 1 for a large t: a p-value stays in [0, 1]
    return float(min(1.0, max(0.0, 1.0 - _t_central_prob(abs(mean) / se, n - 1))))


def mcnemar(a, b) -> dict:
    """Exact two-sided McNemar test of paired 0/1 outcomes a, b (n,) (1 = success).

    Returns {"a_only": #(a=1, b=0), "b_only": #(a=0, b=1), "n", "diff": mean(a − b), "p"}:
    p = min(1, 2·P(X <= min(a_only, b_only))) for X ~ Binomial(a_only + b_only, 1/2); 1 with no discordant pair."""
    a, b = np.asarray(a).reshape(-1), np.asarray(b).reshape(-1)
    if a.shape != b.shape or a.size == 0:
        raise MWMError(f"mcnemar needs two equally long, non-empty outcome vectors, got {a.shape} and {b.shape}")
    if not (np.isin(a, (0, 1)).all() and np.isin(b, (0, 1)).all()):
        raise MWMError("mcnemar needs 0/1 (or boolean) outcomes")
    a, b = a.astype(int), b.astype(int)
    a_only, b_only = int(np.sum((a == 1) & (b == 0))), int(np.sum((a == 0) & (b == 1)))
    m, k = a_only + b_only, min(a_only, b_only)
    # the binomial tail as an exact fraction of integers (2.0**m overflows a float from m = 1024 on)
    tail = fractions.Fraction(sum(math.comb(m, i) for i in range(k + 1)), 2**m)
    return {"a_only": a_only, "b_only": b_only, "n": int(a.size), "diff": float(np.mean(a - b)),
            "p": 1.0 if m == 0 else float(min(1.0, 2.0 * tail))}


def holm(pvalues) -> list[float]:
    """Holm-adjusted p-values, in the order given: the i-th smallest p times (m − i + 1), made
    non-decreasing in that order and capped at 1. A claim holds at family-wise level α when its
    adjusted p is below α."""
    p = np.asarray(pvalues, np.float64).reshape(-1)
    if p.size and (not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1):
        raise MWMError(f"holm needs p-values in [0, 1], got {p.tolist()}")
    order = np.argsort(p, kind="stable")
    m = p.size
    adjusted = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    out = np.empty(m)
    out[order] = adjusted
    return out.tolist()
