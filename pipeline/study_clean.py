"""The per-sample work of the study in NumPy: runs in time order, sample weights,
acceleration, the speed one window earlier, the follow rules and the per-pass aggregates.

Every function here is pure: arrays in, arrays out. The rows given to
:func:`clean_samples` are the usable staged rows of a batch of simulator files (no
quarantined line, no repeated time stamp), and each run (participant x scenario) is in one
file with its time strictly increasing in line order (the staging guarantees both). The
SQL this replaces (``int_sim_log_kinematics``, ``sim_log_clean`` and the row-level parts
of ``follow_pct``, ``speed_profile`` and ``pass_energy``) did the same arithmetic in the
same order, so the results are the same doubles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.fuel_model import vt_cpfm_fuel_rate_lps
from pipeline.physics import Vehicle, vehicle_power_kw

MPH_TO_MPS = 0.44704
MPH_TO_KMH = 1.609344
TIME_EPS_S = 1e-9
"""Absorbs decimal-to-binary error of time stamps (the ASOF bound)."""
SPEED_EPS_MPH = 1e-9
"""Absorbs decimal-to-binary error at the follow thresholds."""

INFORMATION = ("none", "recommended_speed_voice", "speed_change_voice")
ADVICE = ("increase", "decrease", "no change")


@dataclass(frozen=True)
class FollowRules:
    """The study parameters the per-sample rules use (see ``study.StudyParams``)."""

    zone_upstream_m: float
    zone_downstream_m: float
    recommended_speed_tolerance_mph: float
    speed_change_window_s: float
    speed_change_threshold_mph: float
    stop_speed_mph: float
    pass_complete_tolerance_m: float
    speed_profile_bin_m: float
    max_dt_s: float = float("inf")
    """An interval between consecutive samples of a run longer than this is a logging gap
    (s; the default, no gap ever, is for callers that do not check)."""


@dataclass(frozen=True)
class BusModel:
    """Vehicle (equation 9) and fuel model (equation 8) applied to the speed traces."""

    vehicle: Vehicle
    a0: float
    """L/s."""
    a1: float
    """L/(s kW)."""
    a2: float
    """L/(s kW^2)."""


def run_starts(participant: np.ndarray, scenario: np.ndarray) -> np.ndarray:
    """Start index of each run in rows sorted by run (participant code, scenario)."""
    n = len(participant)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    change = np.r_[True, (participant[1:] != participant[:-1]) | (scenario[1:] != scenario[:-1])]
    return np.flatnonzero(change)


def run_order(participant: np.ndarray, scenario: np.ndarray, time_s: np.ndarray
              ) -> np.ndarray | None:
    """Permutation sorting rows by (participant code, scenario, time), or None when they
    already are."""
    if len(time_s) < 2:
        return None
    p0, p1 = participant[:-1], participant[1:]
    s0, s1 = scenario[:-1], scenario[1:]
    ok = (p1 > p0) | ((p1 == p0) & ((s1 > s0) | ((s1 == s0) & (time_s[1:] > time_s[:-1]))))
    if ok.all():
        return None
    return np.lexsort((time_s, scenario, participant))


def neighbours(values: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(previous, next) value within the run of each row, NaN at the run's ends."""
    n = len(values)
    prev = np.empty(n)
    nxt = np.empty(n)
    if n == 0:
        return prev, nxt
    prev[1:] = values[:-1]
    nxt[:-1] = values[1:]
    first = starts
    last = np.r_[starts[1:] - 1, n - 1]
    prev[first] = np.nan
    nxt[last] = np.nan
    return prev, nxt


def run_median_step(step: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Median per run of the finite ``step`` values (NaN for a run without one); even
    counts give lo + (hi - lo) / 2 of the two middle values, as DuckDB's ``median``."""
    n_runs = len(starts)
    ends = np.r_[starts[1:], len(step)]
    out = np.full(n_runs, np.nan)
    for r, (a, b) in enumerate(zip(starts, ends, strict=True)):
        s = step[a:b]
        s = s[np.isfinite(s)]
        m = len(s)
        if m:
            lo_i, hi_i = (m - 1) // 2, m // 2
            part = np.partition(s, [lo_i, hi_i])
            lo, hi = part[lo_i], part[hi_i]
            out[r] = lo + (hi - lo) * 0.5
    return out


def sample_weights_s(time_s: np.ndarray, t_next: np.ndarray, starts: np.ndarray,
                     median: np.ndarray | None = None) -> np.ndarray:
    """dt_s: time to the next sample of the run; the last sample gets the run's median
    step (0 for a one-sample run), s. ``median``: the runs' median steps when already
    known (:func:`run_median_step`)."""
    step = t_next - time_s
    if median is None:
        median = run_median_step(step, starts)
    last = np.r_[starts[1:] - 1, len(time_s) - 1]
    out = step.copy()
    out[last] = np.where(np.isfinite(median), median, 0.0)
    return out


def gap_weights_s(dt_s: np.ndarray, median_step_s: np.ndarray, starts: np.ndarray,
                  max_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(weight_s, gap): the observed time each sample stands for, s, and whether the
    interval after it is a logging gap.

    Parameters
    ----------
    dt_s : time to the next sample of the run (:func:`sample_weights_s`), s.
    median_step_s : median step of each run (:func:`run_median_step`), s.
    starts : first row of each run.
    max_dt_s : an interval longer than this is a gap, s.

    An interval longer than ``max_dt_s`` lost the rows inside it: the sample before it
    weighs its run's median step (as the last sample of a run does) and the rest of the
    interval is unobserved, so it counts in no follow percentage. Elsewhere weight = dt.
    """
    n = len(dt_s)
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    lengths = np.diff(np.r_[starts, n])
    median = np.repeat(np.where(np.isfinite(median_step_s), median_step_s, 0.0), lengths)
    gap = dt_s > max_dt_s
    # a run's last sample has no next one: its dt is the run's median step already, never
    # a gap (with a median above max_dt_s it was, and the pass integrals bridged it to NaN)
    gap[np.r_[starts[1:] - 1, n - 1]] = False
    return np.where(gap, np.minimum(median, dt_s), dt_s), gap


def below_fraction(v0: np.ndarray, v1: np.ndarray, threshold: float) -> np.ndarray:
    """Share of an interval during which a speed linear from ``v0`` to ``v1`` is below
    ``threshold`` (0-1; all speeds in one unit)."""
    lo, hi = np.minimum(v0, v1), np.maximum(v0, v1)
    with np.errstate(divide="ignore", invalid="ignore"):
        part = (threshold - lo) / (hi - lo)
    return np.where(hi < threshold, 1.0, np.where(lo >= threshold, 0.0, part))


def accel_mps2(logged: np.ndarray, speed_mph: np.ndarray, t_prev: np.ndarray,
               t_next: np.ndarray, v_prev: np.ndarray, v_next: np.ndarray,
               time_s: np.ndarray) -> np.ndarray:
    """Acceleration used for power: the logged value, else central differences of speed
    within the run (one-sided at its ends, 0 for a lone sample), m/s^2."""
    vn = np.where(np.isnan(v_next), speed_mph, v_next)
    vp = np.where(np.isnan(v_prev), speed_mph, v_prev)
    tn = np.where(np.isnan(t_next), time_s, t_next)
    tp = np.where(np.isnan(t_prev), time_s, t_prev)
    span = tn - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        diff = (vn - vp) * MPH_TO_MPS / np.where(span == 0, np.nan, span)
    central = np.where(np.isnan(diff), 0.0, diff)
    return np.where(np.isnan(logged), central, logged)


def speed_before_mph(time_s: np.ndarray, speed_mph: np.ndarray, t_next: np.ndarray,
                     v_next: np.ndarray, starts: np.ndarray, window_s: float,
                     max_dt_s: float = float("inf")) -> np.ndarray:
    """Speed ``window_s`` earlier, linearly interpolated between the samples around that
    instant (the latest sample at or before it and the one after); NaN when the run has no
    sample that early, or when that instant falls inside a logging gap (an interval
    longer than ``max_dt_s``, s: the speed there was not observed), mph."""
    n = len(time_s)
    out = np.full(n, np.nan)
    ends = np.r_[starts[1:], n]
    for a, b in zip(starts, ends, strict=True):
        t = time_s[a:b]
        target = t - window_s
        j = np.searchsorted(t, target + TIME_EPS_S, side="right") - 1
        ok = (j >= 0) & ~(target < t[0] - TIME_EPS_S)
        jj = np.where(ok, j, 0) + a
        t0, v0, t1, v1 = time_s[jj], speed_mph[jj], t_next[jj], v_next[jj]
        flat = np.isnan(t1) | (t1 <= t0)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.maximum(0.0, np.minimum(1.0, (target - t0) / (t1 - t0)))
        value = np.where(flat, v0, v0 + (v1 - v0) * frac)
        in_gap = ~flat & (t1 - t0 > max_dt_s) & (target > t0 + TIME_EPS_S)
        out[a:b] = np.where(ok & ~in_gap, value, np.nan)
    return out


def follow_flags(information: np.ndarray, in_zone: np.ndarray, speed_mph: np.ndarray,
                 recommended_mph: np.ndarray, advice: np.ndarray, speed_before: np.ndarray,
                 rules: FollowRules) -> tuple[np.ndarray, np.ndarray]:
    """(eligible, follows) per sample; ``information`` and ``advice`` are codes into
    :data:`INFORMATION` and :data:`ADVICE` (-1: no advice); ``follows`` is False where not
    eligible (stored as NULL). The speed change is ``speed_mph - speed_before`` (the view
    ``sim_log_clean`` exposes it as ``dv_mph``)."""
    dv = speed_mph - speed_before
    rec_voice = information == 1
    sc_voice = information == 2
    eligible = in_zone & ((rec_voice & ~np.isnan(recommended_mph))
                          | (sc_voice & (advice >= 0) & ~np.isnan(speed_before)))
    thr = rules.speed_change_threshold_mph
    with np.errstate(invalid="ignore"):
        rec_ok = np.abs(speed_mph - recommended_mph) <= rules.recommended_speed_tolerance_mph \
            + SPEED_EPS_MPH
        sc_ok = (((advice == 0) & (dv >= thr - SPEED_EPS_MPH))
                 | ((advice == 1) & (dv <= -thr + SPEED_EPS_MPH))
                 | ((advice == 2) & (np.abs(dv) < thr - SPEED_EPS_MPH)))
    follows = eligible & np.where(rec_voice, rec_ok, sc_ok)
    return eligible, follows


@dataclass(frozen=True)
class Samples:
    """Derived columns of the clean samples, in run and time order (``order`` maps them
    to the input rows)."""

    order: np.ndarray | None
    starts: np.ndarray
    dt_s: np.ndarray
    weight_s: np.ndarray
    """Observed time of the sample (:func:`gap_weights_s`), s."""
    gap: np.ndarray
    """The interval after the sample is a logging gap (longer than ``max_dt_s``)."""
    median_step_s: np.ndarray
    """Median step of each run (NaN for a one-sample run), s."""
    accel_mps2: np.ndarray
    speed_before_mph: np.ndarray
    in_zone: np.ndarray
    eligible: np.ndarray
    follows: np.ndarray


def clean_samples(participant: np.ndarray, scenario: np.ndarray, time_s: np.ndarray,
                  distance_m: np.ndarray, speed_mph: np.ndarray, logged_accel: np.ndarray,
                  recommended_mph: np.ndarray, advice: np.ndarray, information: np.ndarray,
                  rules: FollowRules) -> Samples:
    """The derived columns of ``sim_log_clean`` for the usable rows of a batch.

    Parameters
    ----------
    participant : participant codes (ordered as the names).
    scenario, time_s (s), distance_m (to the stop bar, m), speed_mph, logged_accel
        (m/s^2, NaN when not logged), recommended_mph (NaN when none) : per row.
    advice : codes into :data:`ADVICE`, -1 when none.
    information : codes into :data:`INFORMATION` per row (of the row's scenario).
    rules : the parameters.

    The other arrays of :class:`Samples` are in the order ``order`` gives (None: the
    input order).
    """
    if len(time_s) == 0:
        empty, none = np.zeros(0), np.zeros(0, dtype=bool)
        return Samples(None, np.zeros(0, dtype=np.int64), empty, empty, none, empty, empty,
                       empty, none, none, none)
    order = run_order(participant, scenario, time_s)

    def arranged(a: np.ndarray) -> np.ndarray:
        return a if order is None else a[order]

    p, s, t = arranged(participant), arranged(scenario), arranged(time_s)
    v, d = arranged(speed_mph), arranged(distance_m)
    starts = run_starts(p, s)
    t_prev, t_next = neighbours(t, starts)
    v_prev, v_next = neighbours(v, starts)
    median = run_median_step(t_next - t, starts)
    dt = sample_weights_s(t, t_next, starts, median)
    weight, gap = gap_weights_s(dt, median, starts, rules.max_dt_s)
    acc = accel_mps2(arranged(logged_accel), v, t_prev, t_next, v_prev, v_next, t)
    before = speed_before_mph(t, v, t_next, v_next, starts, rules.speed_change_window_s,
                              rules.max_dt_s)
    in_zone = (d >= -rules.zone_downstream_m) & (d <= rules.zone_upstream_m)
    eligible, follows = follow_flags(arranged(information), in_zone, v,
                                         arranged(recommended_mph), arranged(advice), before,
                                         rules)
    return Samples(order, starts, dt, weight, gap, median, acc, before, in_zone, eligible,
                   follows)


def group_index(*keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(group of each row, first row of each group) for rows grouped by equal keys, the
    groups numbered in the order of the keys (lexicographic).

    Rows whose groups are contiguous blocks (passes and bins in time order) are grouped
    by sorting the blocks only; others by sorting every row.
    """
    n = len(keys[0])
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    change = np.zeros(n, dtype=bool)
    change[0] = True
    for k in keys:
        change[1:] |= k[1:] != k[:-1]
    starts = np.flatnonzero(change)
    block_keys = [k[starts] for k in keys]
    border = np.lexsort(block_keys[::-1])
    same = np.ones(len(starts) - 1, dtype=bool)
    for bk in block_keys:
        sk = bk[border]
        same &= sk[1:] == sk[:-1]
    if not same.any():  # every group is one block
        rank = np.empty(len(starts), dtype=np.int64)
        rank[border] = np.arange(len(starts))
        return rank[np.cumsum(change) - 1], starts[border]
    order = np.lexsort(keys[::-1])
    sk = [k[order] for k in keys]
    change = np.zeros(n, dtype=bool)
    change[0] = True
    for k in sk:
        change[1:] |= k[1:] != k[:-1]
    gid_sorted = np.cumsum(change) - 1
    gid = np.empty(n, dtype=np.int64)
    gid[order] = gid_sorted
    return gid, order[change]


def pass_stats(group: np.ndarray, n_groups: int, dt_s: np.ndarray, distance_m: np.ndarray,
               speed_mph: np.ndarray, accel: np.ndarray, grade: np.ndarray,
               eligible: np.ndarray, follows: np.ndarray, rules: FollowRules,
               bus: BusModel, weight_s: np.ndarray | None = None,
               gap: np.ndarray | None = None, next_speed_mph: np.ndarray | None = None,
               next_accel: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per intersection pass (the in-area samples of a participant x scenario x
    intersection, rows in time order within each pass): the follow-percentage sums and the
    travel and energy figures of ``pass_energy`` (unrounded).

    Parameters
    ----------
    weight_s : observed time per sample (:func:`gap_weights_s`), s; default ``dt_s``.
    gap : the interval after the sample is a logging gap; default none.
    next_speed_mph, next_accel : speed (mph) and acceleration (m/s^2) of the run's next
        sample (needed where ``gap``).

    Follow sums (eligible_s, following_s) use ``weight_s``: a gap is no observed time.
    Time integrals over the elapsed time (duration, mean speed, stopped time, fuel,
    positive energy) bridge a gap linearly: over a gap interval the speed is taken as
    linear between the samples on either side, and fuel rate and power as linear
    (trapezoid) between their values there; elsewhere the sample's value holds for dt.

    Returns
    -------
    Columns: n_samples, duration_s, d_max_m, d_min_m, min_speed_mph, mean_speed_mph,
    stops, stopped_s, fuel_ml, positive_energy_kwh, n_eligible,
    eligible_s, following_s, n_gaps, gap_s (summed length of the gap intervals, s).
    """
    def total(w: np.ndarray) -> np.ndarray:
        return np.bincount(group, weights=w, minlength=n_groups)

    weight = dt_s if weight_s is None else weight_s
    gap_at = np.zeros(0, dtype=np.int64) if gap is None else np.flatnonzero(gap)
    n = np.bincount(group, minlength=n_groups)
    duration = total(dt_s)
    d_max = np.full(n_groups, -np.inf)
    np.maximum.at(d_max, group, distance_m)
    d_min = np.full(n_groups, np.inf)
    np.minimum.at(d_min, group, distance_m)
    v_min = np.full(n_groups, np.inf)
    np.minimum.at(v_min, group, speed_mph)
    stopped = speed_mph < rules.stop_speed_mph
    power = vehicle_power_kw(bus.vehicle, speed_mph * MPH_TO_KMH, accel, grade)
    fuel = vt_cpfm_fuel_rate_lps(power, bus.a0, bus.a1, bus.a2)
    speed_dt = speed_mph * dt_s
    stopped_dt = np.where(stopped, dt_s, 0.0)
    fuel_dt = fuel * dt_s
    positive_dt = np.maximum(power, 0.0) * dt_s
    if len(gap_at):
        # linear across each gap: the trapezoid between this sample and the run's next
        v1 = next_speed_mph[gap_at]
        p1 = vehicle_power_kw(bus.vehicle, v1 * MPH_TO_KMH, next_accel[gap_at], grade[gap_at])
        f1 = vt_cpfm_fuel_rate_lps(p1, bus.a0, bus.a1, bus.a2)
        h = dt_s[gap_at]
        speed_dt[gap_at] = 0.5 * (speed_mph[gap_at] + v1) * h
        stopped_dt[gap_at] = below_fraction(speed_mph[gap_at], v1, rules.stop_speed_mph) * h
        fuel_dt[gap_at] = 0.5 * (fuel[gap_at] + f1) * h
        positive_dt[gap_at] = 0.5 * (np.maximum(power[gap_at], 0.0) + np.maximum(p1, 0.0)) * h
    speed_sum = total(speed_dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_speed = np.where(duration > 0, speed_sum / duration, total(speed_mph) / n)
    # a stop starts at a stopped sample whose predecessor in the pass is not stopped
    order = np.argsort(group, kind="stable")
    g, st = group[order], stopped[order]
    before = np.r_[False, st[:-1]] & np.r_[False, g[1:] == g[:-1]]
    starts_stop = np.zeros(len(group), dtype=bool)
    starts_stop[order] = st & ~before
    is_gap = np.zeros(len(group)) if gap is None else gap.astype(float)
    return {
        "n_samples": n.astype(np.int64),
        "duration_s": duration,
        "d_max_m": d_max,
        "d_min_m": d_min,
        "min_speed_mph": v_min,
        "mean_speed_mph": mean_speed,
        "stops": np.bincount(group, weights=starts_stop, minlength=n_groups).astype(np.int64),
        "stopped_s": total(stopped_dt),
        "fuel_ml": total(fuel_dt) * 1000.0,
        "positive_energy_kwh": total(positive_dt) / 3600.0,
        "n_eligible": np.bincount(group, weights=eligible, minlength=n_groups).astype(np.int64),
        "eligible_s": total(np.where(eligible, weight, 0.0)),
        "following_s": total(np.where(follows, weight, 0.0)),
        "n_gaps": np.bincount(group, weights=is_gap, minlength=n_groups).astype(np.int64),
        "gap_s": total(np.where(is_gap > 0, dt_s, 0.0)),
    }


def bin_centre_m(distance_m: np.ndarray, bin_m: float) -> np.ndarray:
    """Centre of the speed-profile distance bin of each sample, m."""
    return (np.floor(distance_m / bin_m) + 0.5) * bin_m


def bin_stats(group: np.ndarray, n_groups: int, dt_s: np.ndarray, speed_mph: np.ndarray,
              recommended_mph: np.ndarray) -> dict[str, np.ndarray]:
    """Per pass and distance bin: the time-weighted mean speed (the plain mean when the
    weights sum to 0) and the mean recommended speed (NaN when none), mph."""
    n = np.bincount(group, minlength=n_groups)
    w = np.bincount(group, weights=dt_s, minlength=n_groups)
    vw = np.bincount(group, weights=speed_mph * dt_s, minlength=n_groups)
    v = np.bincount(group, weights=speed_mph, minlength=n_groups)
    has_rec = ~np.isnan(recommended_mph)
    n_rec = np.bincount(group, weights=has_rec, minlength=n_groups)
    rec = np.bincount(group, weights=np.where(has_rec, recommended_mph, 0.0), minlength=n_groups)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.where(w > 0, vw / w, v / n)
        mean_rec = np.where(n_rec > 0, rec / n_rec, np.nan)
    return {"speed_mph": speed, "recommended_speed_mph": mean_rec}
