"""The paper's claims, declared once: statement, statistic, side, threshold, minimum evidence.

``CLAIMS`` is the one table. A run evaluates it on its own results (``claims``: the statistic
on the claim's side of its threshold -> **reproduced**, else **not reproduced**; a claim
without its minimum evidence gets no verdict and is left out); a campaign evaluates the same
declarations on every seed of a setting (``claim_statistics``) and gives a verdict from the
Student-t interval of the per-seed statistic (``interval_verdict``). So a run and a one-seed
campaign give the same verdict on every claim (tests/harness/campaign/test_campaign.py).

Statistics are read from typed results: the LQG sweep rows (``moms.lqg.SweepRow``) and the
Table 2 rows (``moms.reduction.Table2Row``). Curves are compared by ``compare_curves``: the mean
log10 ratio sigma_y(a) / sigma_y(b) at equal sigma_u, on the curves' common sigma_u range.

Thresholds (and why):

* MOMS equals the full model's static completeness: max |err(MOMS) - err(full)| below
  ``EQUAL_TOL_PCT`` = 1e-6 percentage points. The two receptances are equal in exact arithmetic
  (Eq. 15 keeps the static response, Eq. 29); measured differences are ~1e-12, so 1e-6 leaves six
  orders of magnitude for round-off and still fails any truncation loss (>= 1e-3 here).
* The other ROMs are less complete: min over the other ROMs and N_C of err(ROM) - err(MOMS)
  above 0 (the claim is an ordering; any loss counts).
* BR / MT-MSV outperform MOMS except at high effort: one statement, one statistic, the smaller
  of the low/mid-effort log ratio (BR better: > 0) and the low/mid minus the high-effort log
  ratio (the gap closes at high effort: > 0); above 0 means both parts hold.
* MOMS *significantly* outperforms MT-MSM ordered by Eq. 27: mean log ratio below
  ``SIGNIFICANT_LOG_RATIO`` = -0.01 (sigma_y at least 2.3 % lower at equal sigma_u), above the
  ~0.1 % differences of curves that the method choice does not change.
* Hybrid feedback favours MOMS more than collocated: the larger of the hybrid mean log ratio
  (MOMS better: < 0) and hybrid minus collocated (more pronounced: < 0); below 0.
* Noncollocated feedback is *much* less robust: the fraction of its designs unstable on the
  truth minus the collocated fraction, above ``MUCH_LESS_ROBUST`` = 0.10 (10 percentage points
  of the designs). 2 unstable designs of 410 (0.5 points) do not make "much".

Ties: every claim states a strict order, and a statistic within ``TIE_TOL`` = 1e-9 of its
threshold is a tie, which does not reproduce it (``ClaimSpec.boundary``). An equality of exact
arithmetic lands within round-off of the threshold, on either side by the CPU's summation order
(two equal 2 % gaps differ by +3e-18 in log10 on one machine, by <= 0 on another; MOMS and the
full model's static completeness by ~1e-12 percentage points), so without the band such a
verdict would depend on the machine. 1e-9 is 1e3 times that round-off and below any difference
a claim is about (1e-9 in log10 is 2e-7 % of sigma_y; 1e-9 percentage points of Table 2).

Minimum evidence: a curve comparison needs ``MIN_CURVE_POINTS`` stable designs on each curve and
a common sigma_u range; the robustness claim needs ``MIN_DESIGNS`` designs per feedback set (so
that one design is at most a tenth of the threshold); an interval needs ``MIN_SEEDS`` seeds with
a reading (with one seed the campaign's verdict is that seed's, as a run's).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from moms.lqg import SweepRow
from moms.methods import Method
from moms.reduction import Table2Row

#: Fraction of the common sigma_u range (in log) counted as "high control effort".
HIGH_EFFORT_FRACTION = 1.0 / 3.0
#: Number of log-spaced sigma_u points on which curves are compared.
N_COMPARE = 60
#: "Equal static completeness" (MOMS vs the full identified model), percentage points (module docstring).
EQUAL_TOL_PCT = 1e-6
#: "Significantly outperforms": mean log10 sigma_y ratio below this (2.3 % lower sigma_y).
SIGNIFICANT_LOG_RATIO = -0.01
#: "Much less robust": unstable fraction of the designs, noncollocated minus collocated, above this.
MUCH_LESS_ROBUST = 0.10
#: Half-width of the tie band at a claim's threshold, units of the statistic (module docstring: Ties).
TIE_TOL = 1e-9
#: Stable designs a curve needs to be compared (an interpolation needs two points).
MIN_CURVE_POINTS = 2
#: Designs per feedback set the robustness claim needs (one design <= a tenth of its threshold).
MIN_DESIGNS = 10
#: Seeds with a reading a campaign interval needs.
MIN_SEEDS = 2
#: Confidence level of a campaign interval (two-sided).
CONFIDENCE = 0.95
#: Verdicts.
REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
#: Sides of a threshold a claim puts its statistic on.
BELOW, ABOVE = "below", "above"
#: The label of MT-MSM ordered by Eq. 27 in the sweep rows (``harness.stages.control.sweep_roms``).
MSM_EQ27 = Method.MT_MSM.msm_label(27)
#: The methods MOMS is compared with in the hybrid-vs-collocated claim.
HYBRID_OTHERS = (Method.BR, Method.MT_MSV, Method.MT_MSM)


@dataclass(frozen=True)
class Claim:
    """One of the paper's statements, this run's numbers for it, and the verdict."""

    statement: str
    numbers: str
    verdict: str


@dataclass(frozen=True, eq=False)
class ClaimData:
    """What the claims read of a run: its LQG sweep rows, Table 2 rows and ROM orders."""

    sweep: tuple[SweepRow, ...]
    table2: tuple[Table2Row, ...]
    sizes: tuple[int, ...]


@dataclass(frozen=True)
class Reading:
    """A claim's statistic on one run and the numbers the run's report shows for it."""

    value: float
    numbers: str


#: A claim's statistic: (data, N_C or None, the compared method or None) -> reading, or None without the evidence.
Statistic = Callable[[ClaimData, "int | None", "Method | None"], "Reading | None"]


@dataclass(frozen=True)
class ClaimSpec:
    """A claim of the paper, declared once.

    Attributes
    ----------
    statement : the paper's statement (``{n_c}``, ``{other}`` are filled per instance).
    statistic : what the statistic is (campaign table).
    side : ``"below"`` or ``"above"``: where the claim puts the statistic.
    threshold : the boundary (units of the statistic).
    log_ratio : the statistic is a log10 ratio (a campaign shows 10**x).
    min_evidence : what a reading needs (``read`` returns ``None`` without it).
    read : the statistic of one run.
    per_size : one instance per ROM order N_C.
    others : one instance per compared method (``{other}``), or none.
    """

    statement: str
    statistic: str
    side: str
    threshold: float
    log_ratio: bool
    min_evidence: str
    read: Statistic
    per_size: bool = False
    others: tuple[Method, ...] = ()

    @property
    def boundary(self) -> float:
        """The threshold moved by ``TIE_TOL`` to the claim's side: a value must pass it to hold."""
        return boundary(self.threshold, self.side)

    def holds(self, value: float) -> bool:
        """Whether ``value`` is on the claim's side of the threshold, beyond the tie band."""
        return value < self.boundary if self.side == BELOW else value > self.boundary


@dataclass(frozen=True)
class ClaimInstance:
    """A claim at one N_C and compared method: the declaration it evaluates and its texts."""

    spec: ClaimSpec
    n_c: int | None
    other: Method | None

    @property
    def statement(self) -> str:
        """The statement with N_C and the method filled in."""
        return self.spec.statement.format(n_c=self.n_c, other=self.other.label if self.other else "")

    @property
    def statistic(self) -> str:
        """The statistic's description with the method filled in."""
        return self.spec.statistic.format(other=self.other.label if self.other else "")

    def read(self, data: ClaimData) -> Reading | None:
        """The statistic of one run (``None`` without the minimum evidence)."""
        return self.spec.read(data, self.n_c, self.other)


# --------------------------------------------------------------------------- curves


def curve(rows: Sequence[SweepRow], method: str, n_c: int | None, feedback: str) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_u, sigma_y) of the stable designs of one curve, sorted by sigma_u.

    Parameters
    ----------
    rows : LQG sweep rows. method : the rows' method label. n_c : ROM order (``None``: any).
    feedback : feedback set name.

    Returns
    -------
    (n,) sigma_u in N^2 and (n,) sigma_y in (m/s)^2.
    """
    rs = [r for r in rows if r.method == method and r.feedback == feedback and r.stable
          and (n_c is None or r.n_c == n_c)]
    su = np.array([r.sigma_u for r in rs])
    sy = np.array([r.sigma_y for r in rs])
    k = np.argsort(su)
    return su[k], sy[k]


@dataclass(frozen=True)
class CurveComparison:
    """Mean log10 sigma_y(a) / sigma_y(b) at equal sigma_u: overall, at high and at low/mid effort."""

    mean_log_ratio: float
    high_effort_log_ratio: float
    low_mid_effort_log_ratio: float
    sigma_u_range: tuple[float, float]


def log_ratio_curve(rows: Sequence[SweepRow], a: str, b: str, *, n_c_a: int | None, n_c_b: int | None, feedback: str,
                    points: int = N_COMPARE) -> tuple[np.ndarray, np.ndarray] | None:
    """log10 sigma_y(a) / sigma_y(b) at equal sigma_u, on the curves' common sigma_u range.

    Each curve (``curve``) is interpolated linearly in log-log at ``points`` log-spaced sigma_u; ``None``
    if a curve has fewer than ``MIN_CURVE_POINTS`` stable designs or there is no common range.

    Parameters
    ----------
    rows : LQG sweep rows. a, b : method labels. n_c_a, n_c_b : their orders (``None``: any, e.g. a full model).
    feedback : feedback set name. points : grid size.

    Returns
    -------
    ((points,) sigma_u in N^2, (points,) log10 ratio), or ``None``.
    """
    ua, ya = curve(rows, a, n_c_a, feedback)
    ub, yb = curve(rows, b, n_c_b, feedback)
    if len(ua) < MIN_CURVE_POINTS or len(ub) < MIN_CURVE_POINTS:
        return None
    lo, hi = max(ua[0], ub[0]), min(ua[-1], ub[-1])
    if not hi > lo:
        return None
    g = np.logspace(np.log10(lo), np.log10(hi), points)
    la = np.interp(np.log10(g), np.log10(ua), np.log10(ya))
    lb = np.interp(np.log10(g), np.log10(ub), np.log10(yb))
    return g, la - lb


def compare_curves(rows: Sequence[SweepRow], a: str, b: str, *, n_c: int, feedback: str) -> CurveComparison | None:
    """Mean log10 ratio sigma_y(a) / sigma_y(b) at equal sigma_u, overall and at high effort.

    Negative means ``a`` suppresses the output better (lower curve) for the same control effort.
    The ratio is ``log_ratio_curve`` at ``N_COMPARE`` points; ``None`` without its evidence.

    Parameters
    ----------
    rows : LQG sweep rows. a, b : method labels. n_c : ROM order. feedback : feedback set name.
    """
    rc = log_ratio_curve(rows, a, b, n_c_a=n_c, n_c_b=n_c, feedback=feedback)
    if rc is None:
        return None
    g, d = rc
    lo, hi = g[0], g[-1]
    high = np.log10(g) >= np.log10(hi) - HIGH_EFFORT_FRACTION * (np.log10(hi) - np.log10(lo))
    return CurveComparison(mean_log_ratio=float(d.mean()), high_effort_log_ratio=float(d[high].mean()),
                           low_mid_effort_log_ratio=float(d[~high].mean()), sigma_u_range=(float(lo), float(hi)))


def _pct(lr: float) -> str:
    return f"{100 * (10**lr - 1):+.1f} %"


# --------------------------------------------------------------------------- the statistics


def _full_row(data: ClaimData) -> Table2Row | None:
    return next((r for r in data.table2 if r.model == Method.FULL.label), None)


def _moms_equals_full(data: ClaimData, n_c: int | None, other: Method | None) -> Reading | None:
    full = _full_row(data)
    moms_rows = [r for r in data.table2 if r.model == Method.MOMS.label]
    if full is None or not moms_rows:
        return None
    dev = max(abs(r.percent_error_norm - full.percent_error_norm) for r in moms_rows)
    moms_txt = ", ".join(f"{r.percent_error_norm:.4f} %" for r in moms_rows)
    return Reading(dev, f"full {full.percent_error_norm:.4f} %, MOMS {moms_txt} (max difference {dev:.1e} "
                        "percentage points)")


def _others_less_complete(data: ClaimData, n_c: int | None, other: Method | None) -> Reading | None:
    moms = {r.n_c: r.percent_error_norm for r in data.table2 if r.model == Method.MOMS.label}
    others = [r for r in data.table2 if r.model not in (Method.FULL.label, Method.MOMS.label)]
    margins = [r.percent_error_norm - moms[r.n_c] for r in others if r.n_c in moms]
    if not margins:
        return None
    return Reading(min(margins), ", ".join(f"{r.model} {r.n_c}: {r.percent_error_norm:.4f} %" for r in others))


def _others_better_but_high_effort(data: ClaimData, n_c: int | None, other: Method | None) -> Reading | None:
    c = compare_curves(data.sweep, Method.MOMS.label, other.label, n_c=n_c, feedback="collocated")
    if c is None:
        return None
    value = min(c.low_mid_effort_log_ratio, c.low_mid_effort_log_ratio - c.high_effort_log_ratio)
    return Reading(value, f"sigma_y(MOMS)/sigma_y({other.label}) at equal sigma_u: low/mid effort "
                          f"{_pct(c.low_mid_effort_log_ratio)}, high effort {_pct(c.high_effort_log_ratio)}")


def _moms_beats_msm27(data: ClaimData, n_c: int | None, other: Method | None) -> Reading | None:
    c = compare_curves(data.sweep, Method.MOMS.label, MSM_EQ27, n_c=n_c, feedback="collocated")
    if c is None:
        return None
    return Reading(c.mean_log_ratio,
                   f"sigma_y(MOMS)/sigma_y(MT-MSM Eq. 27) at equal sigma_u: mean {_pct(c.mean_log_ratio)}")


def _hybrid_more_pronounced(data: ClaimData, n_c: int | None, other: Method | None) -> Reading | None:
    gains = {}
    for fb in ("collocated", "hybrid"):
        cs = [compare_curves(data.sweep, Method.MOMS.label, o.label, n_c=n_c, feedback=fb) for o in HYBRID_OTHERS]
        cs = [x.mean_log_ratio for x in cs if x is not None]
        if cs:
            gains[fb] = float(np.mean(cs))
    if len(gains) != 2:
        return None
    return Reading(max(gains["hybrid"] - gains["collocated"], gains["hybrid"]),
                   f"mean sigma_y(MOMS)/sigma_y(others): collocated {_pct(gains['collocated'])}, "
                   f"hybrid {_pct(gains['hybrid'])}")


def _noncollocated_less_robust(data: ClaimData, n_c: int | None, other: Method | None) -> Reading | None:
    swept = [fb for fb in ("collocated", "noncollocated", "hybrid") if any(r.feedback == fb for r in data.sweep)]
    n_uns = {fb: sum(1 for r in data.sweep if r.feedback == fb and not r.stable) for fb in swept}
    n_all = {fb: sum(1 for r in data.sweep if r.feedback == fb) for fb in swept}
    if not {"collocated", "noncollocated"} <= set(swept) or min(n_all.values()) < MIN_DESIGNS:
        return None
    value = n_uns["noncollocated"] / n_all["noncollocated"] - n_uns["collocated"] / n_all["collocated"]
    return Reading(value, ", ".join(f"{fb}: {n_uns[fb]}/{n_all[fb]} designs unstable on the truth" for fb in n_uns))


_CURVES = f"{MIN_CURVE_POINTS} stable designs per curve and a common sigma_u range"

#: The paper's claims, in report order; per-size claims are evaluated N_C by N_C, as a block.
CLAIMS: tuple[ClaimSpec, ...] = (
    ClaimSpec("MOMS static completeness equals the full-order identified model's (Table 2)",
              "max over N_C of abs(err(MOMS) - err(full)), percentage points", BELOW, EQUAL_TOL_PCT, False,
              "Table 2 rows of the full model and MOMS", _moms_equals_full),
    ClaimSpec("The other ROMs have larger static-completeness errors than MOMS (Table 2)",
              "min over the other ROMs and N_C of err(ROM) - err(MOMS), percentage points", ABOVE, 0.0, False,
              "Table 2 rows of MOMS and another ROM at one N_C", _others_less_complete),
    ClaimSpec("Collocated, N_C = {n_c}: {other} outperforms MOMS except at high control effort (Figs. 6-7)",
              "sigma_y(MOMS)/sigma_y({other}) at equal sigma_u: the smaller of the low/mid-effort ratio and "
              "low/mid / high", ABOVE, 0.0, True, _CURVES, _others_better_but_high_effort, per_size=True,
              others=(Method.BR, Method.MT_MSV)),
    ClaimSpec("Collocated, N_C = {n_c}: MOMS significantly outperforms MT-MSM ordered by Eq. 27",
              "sigma_y(MOMS)/sigma_y(MT-MSM Eq. 27) at equal sigma_u, mean over the range", BELOW,
              SIGNIFICANT_LOG_RATIO, True, _CURVES, _moms_beats_msm27, per_size=True),
    ClaimSpec("Hybrid, N_C = {n_c}: MOMS shows a more pronounced improvement over the others than collocated "
              "(Figs. 10-11)",
              "mean sigma_y(MOMS)/sigma_y(others): the larger of hybrid and hybrid / collocated", BELOW, 0.0, True,
              "a compared curve in both feedback sets", _hybrid_more_pronounced, per_size=True),
    ClaimSpec("Noncollocated feedback is much less robust (Figs. 8-9)",
              "fraction of designs unstable on the truth, noncollocated - collocated", ABOVE, MUCH_LESS_ROBUST,
              False, f"{MIN_DESIGNS} designs in each of the two feedback sets", _noncollocated_less_robust),
)


def instances(sizes: Sequence[int], *, table: Sequence[ClaimSpec] = CLAIMS) -> Iterator[ClaimInstance]:
    """The claims of a run with ROM orders ``sizes``, in report order.

    Parameters
    ----------
    sizes : the ROM orders N_C of the sweep.
    table : the declarations (default ``CLAIMS``).
    """
    i = 0
    while i < len(table):
        if not table[i].per_size:
            yield ClaimInstance(table[i], None, None)
            i += 1
            continue
        j = i
        while j < len(table) and table[j].per_size:
            j += 1
        for n_c in sizes:
            for spec in table[i:j]:
                for other in spec.others or (None,):
                    yield ClaimInstance(spec, n_c, other)
        i = j


# --------------------------------------------------------------------------- a run's verdicts


def claims(rows: Sequence[SweepRow], table2: Sequence[Table2Row], *, sizes: Sequence[int]) -> tuple[Claim, ...]:
    """The paper's claims with this run's numbers and verdicts (claims without their evidence left out).

    Parameters
    ----------
    rows : LQG sweep rows of every ROM and reference design.
    table2 : Table 2 rows (static completeness).
    sizes : ROM orders N_C compared.
    """
    data = ClaimData(sweep=tuple(rows), table2=tuple(table2), sizes=tuple(sizes))
    out = []
    for inst in instances(sizes):
        r = inst.read(data)
        if r is not None:
            out.append(Claim(inst.statement, r.numbers, REPRODUCED if inst.spec.holds(r.value) else NOT_REPRODUCED))
    return tuple(out)


# --------------------------------------------------------------------------- across seeds


def t_interval(x: Sequence[float], *, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(mean, lower, upper): Student-t interval of the mean of ``x`` (NaN bounds for fewer than 2 values).

    Parameters
    ----------
    x : one value per seed (NaN values are dropped).
    confidence : two-sided level.
    """
    a = np.asarray([v for v in x if np.isfinite(v)], dtype=float)
    if len(a) == 0:
        return math.nan, math.nan, math.nan
    m = float(a.mean())
    if len(a) < 2:
        return m, math.nan, math.nan
    hw = float(stats.t.ppf(0.5 + confidence / 2, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    return m, m - hw, m + hw


def boundary(threshold: float, side: str, tie: float = TIE_TOL) -> float:
    """``threshold`` moved by ``tie`` to the claim's ``side`` (``"below"`` or ``"above"``): the tie band's far edge."""
    return threshold - tie if side == BELOW else threshold + tie


def interval_verdict(lower: float, upper: float, *, side: str, threshold: float, tie: float = TIE_TOL) -> str:
    """The verdict on a claim from the CI of its per-seed statistic.

    CI entirely beyond the boundary (the threshold moved by ``tie`` to the claim's side, as
    ``ClaimSpec.holds``): **reproduced**; entirely on the other side of it, tie band included:
    **not reproduced**; otherwise (or without an interval) **inconclusive** at this N.

    Parameters
    ----------
    lower, upper : the CI. side : ``"below"`` or ``"above"``. threshold : the claim's boundary.
    tie : half-width of the tie band (units of the statistic).
    """
    if not (np.isfinite(lower) and np.isfinite(upper)):
        return INCONCLUSIVE
    b = boundary(threshold, side, tie)
    if side == BELOW:
        return REPRODUCED if upper < b else NOT_REPRODUCED if lower >= b else INCONCLUSIVE
    return REPRODUCED if lower > b else NOT_REPRODUCED if upper <= b else INCONCLUSIVE


@dataclass(frozen=True)
class ClaimStat:
    """A claim at one campaign setting: the per-seed statistic (NaN without evidence), its interval, the verdict."""

    instance: ClaimInstance
    values: tuple[float, ...]

    @property
    def interval(self) -> tuple[float, float, float]:
        """(mean, lower, upper) of the statistic (log10 for ratios)."""
        return t_interval(self.values)

    @property
    def n(self) -> int:
        """Seeds with a reading."""
        return sum(1 for v in self.values if np.isfinite(v))

    @property
    def fraction_holding(self) -> float:
        """Fraction of the seeds with a reading in which the claim holds."""
        v = [x for x in self.values if np.isfinite(x)]
        return float(np.mean([self.instance.spec.holds(x) for x in v])) if v else math.nan

    @property
    def verdict(self) -> str:
        """From the interval with ``MIN_SEEDS`` readings or more; with one, that seed's (a run's) verdict."""
        spec = self.instance.spec
        if self.n == 1:
            return REPRODUCED if spec.holds(next(v for v in self.values if np.isfinite(v))) else NOT_REPRODUCED
        _, lo, hi = self.interval
        return interval_verdict(lo, hi, side=spec.side, threshold=spec.threshold)


def claim_statistics(runs: Sequence[ClaimData]) -> list[ClaimStat]:
    """Every claim of ``CLAIMS`` as a statistic over the seeds (runs) of one setting.

    Parameters
    ----------
    runs : one per seed, with the same ROM orders (the first run's are used).

    Returns
    -------
    The claims with a reading in at least one run, in ``claims`` order.
    """
    if not runs:
        return []
    out = [ClaimStat(inst, tuple(math.nan if (r := inst.read(d)) is None else r.value for d in runs))
           for inst in instances(runs[0].sizes)]
    return [s for s in out if s.n > 0]  # as a run leaves out a claim without its evidence
