"""Significance tests comparing a policy's per-trajectory costs against a baseline.

Each policy F is evaluated on the same evaluation trajectories and yields Γ(F): one mean cost
per trajectory (n = 1000 in the thesis). The thesis's Table 4.4 (and Table 4.5) compares every
policy against the baseline F_DP(6) with a two-sample t-test and lays each row out as::

    Policy | T-value | DoF | Significance (p) | Mean | Std. Dev. | Lower | Upper

where ``Mean`` is the difference of means (policy − baseline), ``Std. Dev.`` is
``sqrt((σ1² + σ2²) / 2)`` (σ = sample standard deviation, ddof=1) and ``Lower``/``Upper`` bound
the confidence interval of the mean difference (99.9 % by default).

Two hypotheses are reported, each as one :class:`TTestRow`:

* ``"H1"``: two-sided, H1_0 "the means are equal"; interval ``[lower, upper]`` two-sided.
* ``"H2"``: one-sided, alternative "policy is cheaper than the baseline" (mean difference < 0);
  ``p = P(T <= t)`` and the interval is ``(-inf, upper]``.

Because the trajectories are shared between policies a paired test (:func:`paired_rows`) is also
valid; it uses the same row layout with DoF ``n − 1`` and the std. dev. of the differences.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

__all__ = [
    "TTestRow",
    "format_csv",
    "format_markdown",
    "paired_rows",
    "two_sample_rows",
    "two_sample_rows_from_stats",
]

Hypothesis = Literal["H1", "H2"]

_HYPOTHESIS_TITLES: dict[str, str] = {
    "H1": "H1: two-sided (H1_0: means are equal)",
    "H2": "H2: one-sided (alternative: policy cheaper than baseline, mean difference < 0)",
}
_COLUMNS = ("Policy", "T-value", "DoF", "Significance", "Mean", "Std. Dev.", "Lower", "Upper")
_CSV_FIELDS = ("test", "hypothesis", "policy", "t", "dof", "p", "mean_diff", "std_dev", "lower", "upper")


@dataclass(frozen=True)
class TTestRow:
    """One row of the thesis's Table 4.4 layout.

    Attributes:
        policy: policy name, e.g. ``"F_Q(0.1)"``.
        hypothesis: ``"H1"`` (two-sided) or ``"H2"`` (one-sided, policy < baseline).
        t: t statistic of (policy − baseline).
        dof: degrees of freedom (``n1 + n2 − 2`` for two-sample, ``n − 1`` for paired).
        p: p-value (two-sided for H1, ``P(T <= t)`` for H2).
        mean_diff: mean of policy minus mean of baseline.
        std_dev: ``sqrt((σ1² + σ2²) / 2)`` for two-sample rows, std. dev. of the differences
            (ddof=1) for paired rows.
        lower: lower confidence bound (``-inf`` for H2).
        upper: upper confidence bound.
        test: ``"two-sample"`` or ``"paired"`` (rows of :func:`two_sample_rows`,
            :func:`two_sample_rows_from_stats` and :func:`paired_rows`), ``""`` if not said.
    """

    policy: str
    hypothesis: Hypothesis
    t: float
    dof: int
    p: float
    mean_diff: float
    std_dev: float
    lower: float
    upper: float
    test: str = ""

    def __post_init__(self) -> None:
        if self.hypothesis not in _HYPOTHESIS_TITLES:
            raise ValueError(f"hypothesis must be 'H1' or 'H2', got {self.hypothesis!r}")
        if self.test not in ("", "two-sample", "paired"):
            raise ValueError(f"test must be 'two-sample', 'paired' or '', got {self.test!r}")

    def to_dict(self) -> dict[str, str | int | float]:
        """Return the row as a dict of built-in ``str``/``int``/``float`` values.

        Choice for infinities: ``lower`` of an H2 row stays ``float('-inf')`` (no string, no
        ``None``) so the dict round-trips losslessly. ``json.dumps`` (default ``allow_nan=True``)
        writes it as ``-Infinity`` and ``json.loads`` reads it back as ``-inf``. The project's
        summaries are strict RFC 8259 JSON (``shared.strict_json``), where it is ``null``: in a
        row, an H2 row's ``lower`` is null (−∞), and ``t`` is null only for samples whose
        difference has a zero standard error and a non-zero mean (t = ±∞, its sign that of
        ``mean_diff``; see :func:`_rows`).
        """
        out: dict[str, str | int | float] = {}
        for key, value in asdict(self).items():
            if key in ("policy", "hypothesis", "test"):
                out[key] = str(value)
            elif key == "dof":
                out[key] = int(value)
            else:
                out[key] = float(value)
        return out


def _validate_array(values: ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    if arr.size < 2:
        raise ValueError(f"{name} must contain at least 2 values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must contain only finite values (no NaN or inf)")
    return arr


def _validate_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be strictly between 0 and 1, got {confidence}")


def _validate_summary(mean: float, std: float, n: int, name: str) -> None:
    if not math.isfinite(mean):
        raise ValueError(f"{name} mean must be finite, got {mean}")
    if not (math.isfinite(std) and std >= 0.0):
        raise ValueError(f"{name} std must be finite and >= 0, got {std}")
    if int(n) != n or n < 2:
        raise ValueError(f"{name} n must be an integer >= 2, got {n}")


def _rows(
    policy: str,
    t_two: float,
    p_two: float,
    t_less: float,
    p_less: float,
    dof: int,
    mean_diff: float,
    std_dev: float,
    se: float,
    confidence: float,
    test: str,
) -> tuple[TTestRow, TTestRow]:
    """Build the (H1, H2) rows; intervals are ``mean_diff ± q * se`` with Student-t quantiles.

    Samples that cannot be told apart at all (a zero standard error and a zero mean difference:
    identical paired samples, or two equal constant ones), where scipy's t is 0/0 = NaN, get the
    limit of samples that differ by nothing: t = 0, p = 1 (H1) and p = 0.5 (H2), what scipy gives
    two identical samples that are not constant; the interval is then [0, 0]. A zero standard
    error with a non-zero difference keeps scipy's t = ±inf and its p-values."""
    if se == 0.0 and mean_diff == 0.0 and (math.isnan(t_two) or math.isnan(t_less)):
        t_two = t_less = 0.0
        p_two, p_less = 1.0, 0.5
    q_two = float(stats.t.ppf(1.0 - (1.0 - confidence) / 2.0, dof))
    q_one = float(stats.t.ppf(confidence, dof))
    d, sd = float(mean_diff), float(std_dev)
    h1 = TTestRow(
        policy, "H1", float(t_two), int(dof), float(p_two), d, sd, d - q_two * se, d + q_two * se, test
    )
    h2 = TTestRow(
        policy, "H2", float(t_less), int(dof), float(p_less), d, sd, -math.inf, d + q_one * se, test
    )
    return h1, h2


def two_sample_rows_from_stats(
    policy_name: str,
    mean1: float,
    std1: float,
    n1: int,
    mean2: float,
    std2: float,
    n2: int,
    confidence: float = 0.999,
) -> tuple[TTestRow, TTestRow]:
    """Equal-variance two-sample t-test rows (H1, H2) from summary statistics.

    Sample 1 is the policy, sample 2 the baseline; ``std1``/``std2`` are sample standard
    deviations (ddof=1). Uses :func:`scipy.stats.ttest_ind_from_stats` with ``equal_var=True``;
    DoF is ``n1 + n2 − 2`` and the interval uses the pooled standard error
    ``sp * sqrt(1/n1 + 1/n2)`` (equal to ``sqrt((σ1² + σ2²) / n)`` when ``n1 == n2 == n``).
    This reproduces Table 4.4 of the thesis from its reported μ, σ and n = 1000.
    """
    _validate_summary(mean1, std1, n1, "policy")
    _validate_summary(mean2, std2, n2, "baseline")
    _validate_confidence(confidence)
    n1, n2 = int(n1), int(n2)
    dof = n1 + n2 - 2
    two = stats.ttest_ind_from_stats(mean1, std1, n1, mean2, std2, n2, equal_var=True)
    less = stats.ttest_ind_from_stats(
        mean1, std1, n1, mean2, std2, n2, equal_var=True, alternative="less"
    )
    pooled_var = ((n1 - 1) * std1**2 + (n2 - 1) * std2**2) / dof
    se = math.sqrt(pooled_var * (1.0 / n1 + 1.0 / n2))
    std_dev = math.sqrt((std1**2 + std2**2) / 2.0)
    return _rows(
        policy_name,
        two.statistic,
        two.pvalue,
        less.statistic,
        less.pvalue,
        dof,
        mean1 - mean2,
        std_dev,
        se,
        confidence,
        "two-sample",
    )


def two_sample_rows(
    policy_name: str,
    gamma_policy: ArrayLike,
    gamma_baseline: ArrayLike,
    confidence: float = 0.999,
) -> tuple[TTestRow, TTestRow]:
    """Equal-variance two-sample t-test rows (H1, H2) from raw per-trajectory costs Γ(F).

    Uses :func:`scipy.stats.ttest_ind` (``equal_var=True``, alternatives ``'two-sided'`` and
    ``'less'``); the remaining columns are as in :func:`two_sample_rows_from_stats`.
    """
    x = _validate_array(gamma_policy, "gamma_policy")
    y = _validate_array(gamma_baseline, "gamma_baseline")
    _validate_confidence(confidence)
    n1, n2 = x.size, y.size
    dof = n1 + n2 - 2
    two = stats.ttest_ind(x, y, equal_var=True)
    less = stats.ttest_ind(x, y, equal_var=True, alternative="less")
    s1, s2 = float(np.std(x, ddof=1)), float(np.std(y, ddof=1))
    pooled_var = ((n1 - 1) * s1**2 + (n2 - 1) * s2**2) / dof
    se = math.sqrt(pooled_var * (1.0 / n1 + 1.0 / n2))
    std_dev = math.sqrt((s1**2 + s2**2) / 2.0)
    return _rows(
        policy_name,
        two.statistic,
        two.pvalue,
        less.statistic,
        less.pvalue,
        dof,
        float(np.mean(x) - np.mean(y)),
        std_dev,
        se,
        confidence,
        "two-sample",
    )


def paired_rows(
    policy_name: str,
    gamma_policy: ArrayLike,
    gamma_baseline: ArrayLike,
    confidence: float = 0.999,
) -> tuple[TTestRow, TTestRow]:
    """Paired t-test rows (H1, H2) on per-trajectory differences Γ(policy) − Γ(baseline).

    Valid because every policy is evaluated on the same trajectories. Uses
    :func:`scipy.stats.ttest_rel` (``'two-sided'`` and ``'less'``); DoF is ``n − 1``, the
    ``std_dev`` column is the std. dev. of the differences (ddof=1) and the interval uses the
    paired standard error ``std_dev / sqrt(n)``.

    Raises:
        ValueError: if an array is invalid or the two arrays differ in length.
    """
    x = _validate_array(gamma_policy, "gamma_policy")
    y = _validate_array(gamma_baseline, "gamma_baseline")
    if x.size != y.size:
        raise ValueError(
            f"paired test needs arrays of equal length, got {x.size} (policy) "
            f"and {y.size} (baseline)"
        )
    _validate_confidence(confidence)
    diff = x - y
    n = diff.size
    two = stats.ttest_rel(x, y)
    less = stats.ttest_rel(x, y, alternative="less")
    sd = float(np.std(diff, ddof=1))
    return _rows(
        policy_name,
        two.statistic,
        two.pvalue,
        less.statistic,
        less.pvalue,
        n - 1,
        float(np.mean(diff)),
        sd,
        sd / math.sqrt(n),
        confidence,
        "paired",
    )


def _fmt_float(value: float) -> str:
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "-Inf" if value < 0 else "Inf"
    return f"{value:.3f}"


def _fmt_p(p: float) -> str:
    """Thesis style: 3 decimals, or scientific (``1.529E-94``) below 0.001."""
    if math.isnan(p):
        return "NaN"
    return f"{p:.3E}" if p < 0.001 else f"{p:.3f}"


def format_markdown(rows: Iterable[TTestRow]) -> str:
    """Render rows as Markdown tables in the thesis's Table 4.4 column order.

    H1 and H2 rows go into separate sections (each only if present), keeping input order;
    ``-inf`` is shown as ``-Inf``.
    """
    rows = list(rows)
    header = "| " + " | ".join(_COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in _COLUMNS) + "|"
    sections: list[str] = []
    for hyp, title in _HYPOTHESIS_TITLES.items():
        selected = [r for r in rows if r.hypothesis == hyp]
        if not selected:
            continue
        lines = [f"### {title}", "", header, rule]
        for r in selected:
            cells: Sequence[str] = (
                r.policy.replace("|", "\\|"),
                _fmt_float(r.t),
                str(r.dof),
                _fmt_p(r.p),
                _fmt_float(r.mean_diff),
                _fmt_float(r.std_dev),
                _fmt_float(r.lower),
                _fmt_float(r.upper),
            )
            lines.append("| " + " | ".join(cells) + " |")
        sections.append("\n".join(lines))
    return "\n\n".join(sections) + "\n"


def format_csv(rows: Iterable[TTestRow]) -> str:
    """Render rows as CSV (header + one line per row) at full float precision.

    Columns: test (two-sample or paired), hypothesis, policy, t, dof, p, mean_diff, std_dev,
    lower, upper. Floats are written with ``repr`` so ``-inf`` appears as ``-inf`` (``float()``
    parses it back).
    """
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=_CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        d = r.to_dict()
        writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in d.items()})
    return buf.getvalue()
