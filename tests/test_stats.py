"""Tests for evaluation.stats (t-test rows in the layout of the thesis's Table 4.4/4.5)."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math

import numpy as np
import pytest
from scipy import stats

from evaluation.stats import (
    TTestRow,
    format_csv,
    format_markdown,
    paired_rows,
    two_sample_rows,
    two_sample_rows_from_stats,
)

N = 1000
BASELINE = (3.936, 2.106)  # F_DP(6): μ, σ as printed in the thesis

# Tolerance policy for reproducing the thesis from its *rounded* inputs.
# The thesis prints μ and σ to 3 decimals, so the true inputs lie in a box μ ± 0.0005,
# σ ± 0.0005 (for policy and baseline). Every reported quantity is monotone in each of these
# four inputs (t = d / se with d linear in the means and se increasing in each σ; p monotone in
# t; CI bounds d ± q·se; the Std. Dev. column increasing in each σ), so its attainable range is
# spanned by the 16 corners of the box. A thesis figure counts as reproduced iff it lies in that
# range widened by half a unit of its own printed precision. For the tiny p-value (1.529E-94)
# the comparison is made on log10(p); the box makes log10(p) vary by about ±0.05 there, i.e. a
# fixed "within 0.1 in log10" tolerance would be the same order but this one is derived.
# For t the box width is ≈ ±0.01 (F_Q(0.1)) to ±0.02 (F_DQ(0.8)), p varies by a few 1e-3.
_IN_HALF_ULP = 0.0005
_OUT_HALF_ULP = 0.0005


def _corner_rows(mean1: float, std1: float, confidence: float = 0.999):
    """(H1, H2) rows at all 16 corners of the rounding box around (policy, baseline) inputs."""
    mean2, std2 = BASELINE
    out = []
    for s in itertools.product((-_IN_HALF_ULP, _IN_HALF_ULP), repeat=4):
        out.append(
            two_sample_rows_from_stats(
                "x", mean1 + s[0], std1 + s[1], N, mean2 + s[2], std2 + s[3], N, confidence
            )
        )
    return out


def _attainable(corners, hyp: int, field: str, thesis: float, log10: bool = False) -> bool:
    vals = [getattr(rows[hyp], field) for rows in corners]
    if log10:
        vals = [math.log10(v) for v in vals]
        # printed as d.dddE-xx: half a unit of the mantissa's last digit, expressed in log10
        mantissa = thesis / 10 ** math.floor(math.log10(thesis))
        half = math.log10(1.0 + 0.0005 / mantissa)
        thesis = math.log10(thesis)
    else:
        half = _OUT_HALF_ULP
    return min(vals) - half <= thesis <= max(vals) + half


# (policy, μ, σ, thesis figures); None = not reported in the brief for that row.
# Keys: t, p1 (two-sided), p2 (one-sided 'less'), mean, sd, lo, hi (two-sided 99.9 % CI),
# up1 (thesis's one-sided upper bound, see test_thesis_one_sided_upper_is_95_percent).
THESIS = [
    (
        "F_Q(0.1)",
        3.768,
        2.274,
        {
            "t": -1.712,
            "p1": 0.087,
            "p2": 0.044,
            "mean": -0.168,
            "sd": 2.192,
            "lo": -0.491,
            "hi": 0.155,
            "up1": -0.006,
        },
    ),
    (
        "F_Q(0.8)",
        6.436,
        2.957,
        {
            "t": 21.780,
            "p1": 1.529e-94,
            "p2": 1.000,
            "mean": 2.501,
            "sd": 2.567,
            "lo": 2.122,
            "hi": 2.879,
            "up1": 2.690,
        },
    ),
    (
        "F_Q(var)",
        3.809,
        2.224,
        {
            "t": -1.309,
            "p1": 0.191,
            "p2": 0.095,
            "mean": -0.127,
            "sd": 2.165,
            "lo": -0.446,
            "hi": 0.192,
            "up1": 0.033,
        },
    ),
    (
        "F_DQ(0.1)",
        3.712,
        2.023,
        {
            "t": -2.425,
            "p1": 0.015,
            "p2": 0.008,
            "mean": None,
            "sd": 2.065,
            "lo": -0.528,
            "hi": 0.080,
            "up1": -0.072,
        },
    ),
    ("F_DQ(0.8)", 7.860, 3.422, {"t": 30.883}),
]


@pytest.mark.parametrize(("name", "mu", "sigma", "exp"), THESIS, ids=[r[0] for r in THESIS])
def test_reproduces_thesis_tables_from_stats(name, mu, sigma, exp):
    h1, h2 = two_sample_rows_from_stats(name, mu, sigma, N, *BASELINE, N)
    corners = _corner_rows(mu, sigma)
    assert h1.policy == h2.policy == name
    assert (h1.hypothesis, h2.hypothesis) == ("H1", "H2")
    assert h1.dof == h2.dof == 1998
    assert h1.t == h2.t
    assert h2.lower == -math.inf
    # Plain nominal checks (computed at the printed inputs) with the coarse tolerances from
    # the brief; the box checks below are the precise, derived version.
    assert h1.t == pytest.approx(exp["t"], abs=0.02)
    assert _attainable(corners, 0, "t", exp["t"])
    checks = [
        (0, "p", "p1"),
        (1, "p", "p2"),
        (0, "mean_diff", "mean"),
        (0, "std_dev", "sd"),
        (0, "lower", "lo"),
        (0, "upper", "hi"),
    ]
    for hyp, field, key in checks:
        thesis = exp.get(key)
        if thesis is None:
            continue
        tiny = field == "p" and thesis < 1e-3
        assert _attainable(corners, hyp, field, thesis, log10=tiny), (name, field, thesis)
        if tiny:
            assert math.log10(getattr((h1, h2)[hyp], field)) == pytest.approx(
                math.log10(thesis), abs=0.1
            )
        else:
            assert getattr((h1, h2)[hyp], field) == pytest.approx(thesis, abs=0.005)


def test_f_q08_values_pinned():
    # Guards against the box check being too loose: the box around F_Q(0.8) is narrow.
    h1, h2 = two_sample_rows_from_stats("F_Q(0.8)", 6.436, 2.957, N, *BASELINE, N)
    assert h1.t == pytest.approx(21.777, abs=1e-3)
    assert math.log10(h1.p) == pytest.approx(math.log10(1.529e-94), abs=0.05)
    assert h2.p == pytest.approx(1.0)
    assert h1.std_dev == pytest.approx(2.567, abs=5e-4)


@pytest.mark.parametrize(("name", "mu", "sigma", "exp"), THESIS[:4], ids=[r[0] for r in THESIS[:4]])
def test_thesis_one_sided_upper_is_95_percent(name, mu, sigma, exp):
    # The brief says the H2 interval is one-sided 99.9 %, but the thesis's printed one-sided
    # upper bounds (-0.006, 2.690, 0.033, -0.072) cannot be reproduced at 99.9 % from the
    # rounded inputs (that gives ≈ 0.135, 2.855, 0.173, 0.062). They are reproduced with a
    # one-sided 95 % bound (q = t.ppf(0.95, 1998) ≈ 1.646). Note q is also ≈ half of the
    # two-sided 99.9 % quantile (1.648), so the thesis may equally have used half the two-sided
    # half-width; both agree within the input rounding. We keep 99.9 % as the default and assert
    # that the thesis figure is attainable only with confidence=0.95.
    assert not _attainable(_corner_rows(mu, sigma, 0.999), 1, "upper", exp["up1"])
    assert _attainable(_corner_rows(mu, sigma, 0.95), 1, "upper", exp["up1"])


def test_f_dq_var_thesis_t_not_reproducible():
    # Table 4.5 lists F_DQ(var) with μ=3.663, σ=2.068 but t=-0.988, p=0.323/0.162. That t/p
    # pair is self-consistent (2·sf(0.988, 1998) = 0.323), but from μ, σ, n=1000 one gets
    # d = -0.273, se ≈ 0.0933, t ≈ -2.925, far outside the rounding box; t = -0.988 would need
    # μ ≈ 3.844. So the thesis's t/p for this row cannot be reproduced; assert what can be.
    h1, h2 = two_sample_rows_from_stats("F_DQ(var)", 3.663, 2.068, N, *BASELINE, N)
    corners = _corner_rows(3.663, 2.068)
    assert not _attainable(corners, 0, "t", -0.988)
    assert h1.t == pytest.approx(-2.925, abs=1e-3)
    assert h1.mean_diff == pytest.approx(-0.273, abs=1e-9)
    assert h1.std_dev == pytest.approx(2.087, abs=5e-4)
    assert h2.p == pytest.approx(h1.p / 2)


def test_raw_arrays_agree_with_from_stats():
    rng = np.random.default_rng(0)
    for n1, n2 in [(1000, 1000), (50, 80)]:
        x = rng.normal(3.8, 2.2, n1)
        y = rng.normal(3.9, 2.1, n2)
        raw = two_sample_rows("P", x, y)
        ref = two_sample_rows_from_stats(
            "P", x.mean(), x.std(ddof=1), n1, y.mean(), y.std(ddof=1), n2
        )
        for a, b in zip(raw, ref, strict=False):
            assert a.hypothesis == b.hypothesis and a.dof == b.dof == n1 + n2 - 2
            for field in ("t", "p", "mean_diff", "std_dev", "lower", "upper"):
                assert getattr(a, field) == pytest.approx(getattr(b, field), rel=1e-9), field


def test_pooled_se_equals_simple_form_for_equal_n():
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1.5, N), rng.normal(0.2, 2.5, N)
    h1, h2 = two_sample_rows("P", x, y)
    se = math.sqrt((x.var(ddof=1) + y.var(ddof=1)) / N)
    d = x.mean() - y.mean()
    assert h1.upper - d == pytest.approx(stats.t.ppf(0.9995, 2 * N - 2) * se, rel=1e-12)
    assert h2.upper - d == pytest.approx(stats.t.ppf(0.999, 2 * N - 2) * se, rel=1e-12)
    assert d - h1.lower == pytest.approx(h1.upper - d, rel=1e-12)


def test_paired_known_shift_matches_hand_computation():
    rng = np.random.default_rng(0)
    baseline = rng.normal(4.0, 2.0, N)
    noise = rng.normal(0.0, 0.5, N)
    noise -= noise.mean()  # mean difference is then exactly the shift
    shift = -0.3
    policy = baseline + shift + noise
    h1, h2 = paired_rows("P", policy, baseline)

    diff = policy - baseline
    mean = diff.mean()
    sd = diff.std(ddof=1)
    se = sd / math.sqrt(N)
    t = mean / se
    dof = N - 1
    assert mean == pytest.approx(shift, abs=1e-12)
    assert h1.mean_diff == pytest.approx(shift, abs=1e-12)
    assert h1.dof == h2.dof == dof
    assert h1.std_dev == pytest.approx(sd, rel=1e-12)
    assert h1.t == pytest.approx(t, rel=1e-10)
    assert h1.p == pytest.approx(2 * stats.t.sf(abs(t), dof), rel=1e-6)
    assert h2.p == pytest.approx(stats.t.cdf(t, dof), rel=1e-6)
    q2 = stats.t.ppf(1 - 0.001 / 2, dof)
    assert (h1.lower, h1.upper) == pytest.approx((mean - q2 * se, mean + q2 * se), rel=1e-12)
    assert h2.lower == -math.inf
    assert h2.upper == pytest.approx(mean + stats.t.ppf(0.999, dof) * se, rel=1e-12)
    # paired is far more powerful than the two-sample test here
    assert h1.p < two_sample_rows("P", policy, baseline)[0].p


def test_one_sided_p_is_half_two_sided_when_t_negative():
    rng = np.random.default_rng(0)
    x, y = rng.normal(3.8, 2.0, N), rng.normal(4.0, 2.0, N)
    for h1, h2 in (
        two_sample_rows("P", x, y),
        paired_rows("P", x, y),
        two_sample_rows_from_stats("P", 3.768, 2.274, N, *BASELINE, N),
    ):
        assert h1.t < 0
        assert h2.p == pytest.approx(h1.p / 2, rel=1e-10)
    # and the complement when t > 0
    h1, h2 = two_sample_rows("P", y, x)
    assert h1.t > 0
    assert h2.p == pytest.approx(1 - h1.p / 2, rel=1e-10)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.ones((3, 2)), "1-D"),
        ([1.0], "at least 2"),
        ([], "at least 2"),
        ([1.0, np.nan, 2.0], "finite"),
        ([1.0, np.inf, 2.0], "finite"),
    ],
)
def test_validation_errors(bad, match):
    good = np.arange(5.0)
    for fn in (two_sample_rows, paired_rows):
        with pytest.raises(ValueError, match=match):
            fn("P", bad, good)
        with pytest.raises(ValueError, match=match):
            fn("P", good, bad)


def test_paired_length_mismatch():
    with pytest.raises(ValueError, match="equal length"):
        paired_rows("P", np.arange(5.0), np.arange(6.0))
    two_sample_rows("P", np.arange(5.0), np.arange(6.0))  # fine for the unpaired test


def test_from_stats_and_confidence_validation():
    with pytest.raises(ValueError, match="n must be"):
        two_sample_rows_from_stats("P", 1.0, 1.0, 1, 1.0, 1.0, 10)
    with pytest.raises(ValueError, match="std"):
        two_sample_rows_from_stats("P", 1.0, -1.0, 10, 1.0, 1.0, 10)
    with pytest.raises(ValueError, match="mean"):
        two_sample_rows_from_stats("P", math.nan, 1.0, 10, 1.0, 1.0, 10)
    with pytest.raises(ValueError, match="confidence"):
        two_sample_rows("P", np.arange(5.0), np.arange(5.0), confidence=1.0)
    with pytest.raises(ValueError, match="hypothesis"):
        TTestRow("P", "H3", 0.0, 1, 1.0, 0.0, 1.0, -1.0, 1.0)  # type: ignore[arg-type]


def _thesis_rows():
    rows = []
    for name, mu, sigma in [("F_Q(0.1)", 3.768, 2.274), ("F_Q(0.8)", 6.436, 2.957)]:
        rows.extend(two_sample_rows_from_stats(name, mu, sigma, N, *BASELINE, N))
    return rows


def test_format_markdown():
    md = format_markdown(_thesis_rows())
    assert "-Inf" in md
    assert "1998" in md
    assert "| Policy | T-value | DoF | Significance | Mean | Std. Dev. | Lower | Upper |" in md
    h1_part, h2_part = md.split("### H2")
    assert "H1" in h1_part and "-Inf" not in h1_part
    assert "| F_Q(0.1) | -1.714 | 1998 | 0.087 | -0.168 | 2.192 | -0.491 | 0.155 |" in h1_part
    assert "| F_Q(0.8) | 21.777 | 1998 | 1.612E-94 | 2.500 | 2.567 | 2.122 | 2.878 |" in h1_part
    assert "| F_Q(0.1) | -1.714 | 1998 | 0.043 | -0.168 | 2.192 | -Inf | 0.135 |" in h2_part
    assert "| F_Q(0.8) | 21.777 | 1998 | 1.000 |" in h2_part


def test_to_dict_and_csv_round_trip():
    rows = _thesis_rows()
    d = rows[1].to_dict()
    assert d["lower"] == -math.inf and d["hypothesis"] == "H2" and d["dof"] == 1998
    assert all(type(v) in (str, int, float) for v in d.values())
    assert json.loads(json.dumps(d)) == d  # -inf survives as -Infinity with allow_nan=True

    parsed = list(csv.DictReader(io.StringIO(format_csv(rows))))
    assert list(parsed[0]) == [
        "test",
        "hypothesis",
        "policy",
        "t",
        "dof",
        "p",
        "mean_diff",
        "std_dev",
        "lower",
        "upper",
    ]
    assert [p["hypothesis"] for p in parsed] == ["H1", "H2", "H1", "H2"]
    assert [p["test"] for p in parsed] == [r.test for r in rows] and rows[0].test in ("two-sample", "paired")
    for row, p in zip(rows, parsed, strict=False):
        assert p["policy"] == row.policy and int(p["dof"]) == row.dof
        for field in ("t", "p", "mean_diff", "std_dev", "lower", "upper"):
            assert float(p[field]) == getattr(row, field)


@pytest.mark.parametrize(
    ("p", "shown"),
    [(0.0015, "0.002"), (0.001, "0.001"), (0.00099, "9.900E-04"), (2.5e-5, "2.500E-05")],
)
def test_markdown_p_format_threshold(p, shown):
    row = TTestRow("P", "H1", 3.5, 1998, p, 0.5, 2.0, 0.1, 0.9)
    assert f"| P | 3.500 | 1998 | {shown} | 0.500 | 2.000 | 0.100 | 0.900 |" in format_markdown(
        [row]
    )


def test_samples_that_cannot_be_told_apart_get_t_0_and_p_1_in_both_tests():
    """Identical paired samples, or two equal constant samples: scipy's t is 0/0 = NaN; ours is
    the limit of samples that differ by nothing, the same in the paired and the two-sample test."""
    x = np.array([3.0, 1.0, 4.0, 1.0, 5.0])
    const = np.full(5, 2.5)
    for rows in (paired_rows("same", x, x), two_sample_rows("const", const, const), paired_rows("const", const, const),
                 two_sample_rows_from_stats("const", 2.5, 0.0, 5, 2.5, 0.0, 5)):
        h1, h2 = rows
        assert (h1.t, h1.p, h2.t, h2.p) == (0.0, 1.0, 0.0, 0.5), rows
        assert (h1.lower, h1.upper, h2.upper) == (0.0, 0.0, 0.0) and h2.lower == -math.inf
    h1, h2 = two_sample_rows("same", x, x)  # not constant: scipy's own answer, unchanged
    assert (h1.t, h1.p, h2.p) == (0.0, 1.0, 0.5)
    h1, h2 = paired_rows("shift", x - 1.0, x)  # a constant non-zero difference: scipy's ±inf stays
    assert h1.t == -math.inf and h1.p == 0.0 and h2.p == 0.0
    assert "NaN" not in format_markdown([*paired_rows("same", x, x)])
