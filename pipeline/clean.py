"""Clean and derive: the per-trip row work of the calibration, vectorised over one component.

A *component* is a set of raw files whose usable rows share no (bus, trip) with any other
file (nearly always one file: one bus and day). Everything the calibration derives per row
depends only on the rows of the same trip, so a component is cleaned alone, once, and its
result cached by the content of its files (``pipeline.clean_store``). The functions here
are pure: NumPy arrays in, new arrays out; nothing reads files or mutates an input.

The rules (one implementation; the warehouse view ``bus_log_clean`` only re-exposes them):

1. Rows are ordered by bus, trip, time, file and line. The first row of a repeated
   timestamp is kept, the others are quarantined as ``duplicate timestamp``.
2. A GPS fix further than ``gps_jump_m`` from *both* neighbours beyond what the logged
   speed explains is quarantined as a GPS jump.
3. A trip splits into segments where consecutive samples are more than ``gap_s`` apart.
4. Acceleration is logged, else the central difference of speed within the segment
   (one-sided at the ends, 0 for a lone sample); distance is the trapezoid of speed.
5. Grade is the median-filtered supplied grade, else the least-squares slope of the
   median-filtered altitude over distance in a window of +/- ``grade_window_m`` of travel
   (used where the window spans at least ``grade_min_span_m``), carried forward (then
   backward, then 0) where undefined, clipped to +/- ``max_abs_grade``.
6. Power is equation (9) (:func:`pipeline.physics.tractive_power_kw`), the operating mode
   :func:`pipeline.fuel_model.opmode_codes`.
7. For the fuel-sensor lag scan, the moments of (max(P, 0), fuel rate L s later) are
   accumulated per trip for L = 0..``max_lag_s`` over pairs in the same segment exactly L s
   apart (the calibration chooses each bus's lag on its calibration trips).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import fuel_model as fm
from pipeline import physics
from pipeline.warehouse import PipelineError

EARTH_RADIUS_M = 6371008.8
"""Mean Earth radius of the haversine distance, m (as the SQL macro ``haversine_m``)."""

VEHICLE_FIELDS = ("mass_kg", "drag_coefficient", "frontal_area_m2", "cr0", "cr1", "cr2",
                  "driveline_efficiency", "altitude_factor", "rotational_mass_factor")
"""Catalog columns equation (9) needs, per bus."""


@dataclass(frozen=True)
class StagedRows:
    """Usable staged rows of one component (units converted, row-level checks passed).

    Attributes
    ----------
    file, line : int arrays
        Index of the row's raw file in the component's sorted file list; line number.
    bus, trip : int arrays
        Codes of bus_id and of (bus_id, trip_id) within the component.
    t_s : float array
        Sample time, s since the epoch (UTC).
    speed_kmh, fuel_rate_lps, altitude_m, latitude, longitude, road_grade, acceleration_mps2
        The staged values; NaN where the raw row had none.
    """

    file: np.ndarray
    line: np.ndarray
    bus: np.ndarray
    trip: np.ndarray
    t_s: np.ndarray
    speed_kmh: np.ndarray
    fuel_rate_lps: np.ndarray
    altitude_m: np.ndarray
    latitude: np.ndarray
    longitude: np.ndarray
    road_grade: np.ndarray
    acceleration_mps2: np.ndarray

    def take(self, index: np.ndarray) -> StagedRows:
        """The rows at ``index`` (this object itself when ``index`` is all rows in order:
        the arrays are never modified, so sharing them is safe)."""
        if len(index) == len(self) and (len(index) == 0 or (
                index[0] == 0 and index[-1] == len(self) - 1
                and bool(np.all(np.diff(index) == 1)))):
            return self
        return StagedRows(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(frozen=True)
class CleanResult:
    """What cleaning one component gives.

    Attributes
    ----------
    rows : StagedRows
        The clean rows, ordered by bus, trip and time.
    segment : int array
        Segment number within the trip (from 0).
    accel_mps2, grade, distance_m, power_kw : float arrays
        Derived per clean row (m/s^2, rise/run, m from the segment start, kW).
    opmode : int array
        Operating-mode bin per clean row.
    rejected : int array
        Indices into the *input* rows quarantined here.
    reasons : list of str
        Reason per rejected row.
    lag_moments : dict
        trip code (``rows.trip``) -> moments of (max(P, 0), fuel rate lag s later) per lag
        0..max_lag (:func:`lag_scan_moments`).
    """

    rows: StagedRows
    segment: np.ndarray
    accel_mps2: np.ndarray
    grade: np.ndarray
    distance_m: np.ndarray
    power_kw: np.ndarray
    opmode: np.ndarray
    rejected: np.ndarray
    reasons: list[str]
    lag_moments: dict


def _haversine_from(dlat_rad, dlon_deg, cos_lat1, cos_lat2):
    """The haversine formula from the latitude difference (rad), the longitude difference
    (degrees) and the two latitudes' cosines, m."""
    h = (np.sin(dlat_rad / 2.0) ** 2
         + cos_lat1 * cos_lat2 * np.sin(np.radians(dlon_deg) / 2.0) ** 2)
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(h))


def haversine_m(lat1, lon1, lat2, lon2):
    """Great-circle distance between WGS-84 points, m (NaN where a coordinate is)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    return _haversine_from(p2 - p1, lon2 - lon1, np.cos(p1), np.cos(p2))


def consecutive_haversine_m(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """:func:`haversine_m` from each fix to the next (length n - 1), m: the same arithmetic,
    with each row's latitude converted and its cosine taken once instead of twice."""
    rad = np.radians(lat)
    cos_lat = np.cos(rad)
    return _haversine_from(np.diff(rad), np.diff(lon), cos_lat[:-1], cos_lat[1:])


def round_half_away(x: np.ndarray) -> np.ndarray:
    """Round to integers, halves away from zero (SQL ``round``; NumPy rounds to even)."""
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def sort_order(rows: StagedRows) -> np.ndarray:
    """Indices ordering rows by bus, trip, time, file, line (no sort when they already
    are: one file of one bus in time order, the usual case)."""
    b, tr, t = rows.bus, rows.trip, rows.t_s
    if len(t) < 2 or (np.all(b[1:] >= b[:-1]) and np.all(
            (b[1:] > b[:-1]) | (tr[1:] > tr[:-1])
            | ((tr[1:] == tr[:-1]) & ((t[1:] > t[:-1]) | ((t[1:] == t[:-1]) & (
                (rows.file[1:] > rows.file[:-1])
                | ((rows.file[1:] == rows.file[:-1]) & (rows.line[1:] > rows.line[:-1])))))))):
        return np.arange(len(t))
    return np.lexsort((rows.line, rows.file, rows.t_s, rows.trip, rows.bus))


def dense_codes(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted distinct values, code of each value) for small non-negative integers: the
    result of ``np.unique(values, return_inverse=True)`` without sorting."""
    if len(values) == 0:
        return values[:0], values[:0]
    seen = np.zeros(int(values.max()) + 1, dtype=bool)
    seen[values] = True
    distinct = np.flatnonzero(seen)
    code = np.cumsum(seen) - 1
    return distinct, code[values]


def run_starts(*keys: np.ndarray) -> np.ndarray:
    """Boolean array: True where a row starts a new run of equal ``keys`` (sorted rows)."""
    n = len(keys[0])
    start = np.zeros(n, dtype=bool)
    if n:
        start[0] = True
        for k in keys:
            start[1:] |= k[1:] != k[:-1]
    return start


def run_bounds(start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the first and last index of its run (``start`` from :func:`run_starts`)."""
    n = len(start)
    first = np.maximum.accumulate(np.where(start, np.arange(n), 0))
    ends = np.append(np.flatnonzero(start)[1:] - 1, n - 1) if n else np.array([], int)
    last = ends[np.cumsum(start) - 1] if n else np.array([], int)
    return first, last


def neighbour(values: np.ndarray, start: np.ndarray, step: int) -> np.ndarray:
    """values[i + step] within the same run, NaN outside it (step = -1 or +1)."""
    out = np.full(len(values), np.nan)
    if len(values) == 0:
        return out
    if step == -1:
        out[1:] = values[:-1]
        out[start] = np.nan
    else:
        out[:-1] = values[1:]
        out[np.append(start[1:], True)] = np.nan
    return out


def gps_jump_excess_m(rows: StagedRows, start: np.ndarray) -> np.ndarray:
    """Per row, the smaller distance (m) its fix moved beyond what speed explains to either
    neighbour in the trip; NaN where a neighbour or coordinate is missing."""
    lat, lon, t, v = rows.latitude, rows.longitude, rows.t_s, rows.speed_kmh
    n = len(t)
    if n == 0 or np.isnan(lat).all():
        return np.full(n, np.nan)
    # one distance per consecutive pair; NaN across a trip boundary
    step = np.full(n + 1, np.nan)
    step[1:n] = consecutive_haversine_m(lat, lon)
    step[1:n][start[1:]] = np.nan
    t_p, t_n = neighbour(t, start, -1), neighbour(t, start, +1)
    v_p, v_n = neighbour(v, start, -1), neighbour(v, start, +1)
    with np.errstate(invalid="ignore"):
        excess_prev = step[:n] - np.fmax(v_p, v) / physics.KMH_PER_MPS * (t - t_p)
        excess_next = step[1:] - np.fmax(v_n, v) / physics.KMH_PER_MPS * (t_n - t)
    return np.minimum(excess_prev, excess_next)


def running_median(values: np.ndarray, first: np.ndarray, last: np.ndarray, half_width: int
                   ) -> np.ndarray:
    """Median of ``values`` over rows i-w..i+w clipped to the run [first, last], NaN ignored
    (the mean of the two middle values for an even count; NaN when none is finite)."""
    n = len(values)
    nan = np.isnan(values)
    if n == 0 or nan.all():
        return np.full(n, np.nan)
    width = 2 * half_width + 1
    out = np.empty(n)
    # rows whose whole window lies in their run and holds no NaN: one partition each
    idx = np.arange(n)
    # a NaN within i-w..i+w (prefix counts: any n, also shorter than the window)
    nan_count = np.concatenate([[0], np.cumsum(nan)])
    nan_near = (nan_count[np.minimum(idx + half_width + 1, n)]
                - nan_count[np.maximum(idx - half_width, 0)]) > 0
    full = (idx - half_width >= first) & (idx + half_width <= last) & ~nan_near
    rows = np.flatnonzero(full)
    if len(rows):
        from scipy import ndimage

        # SciPy's running median (a selection per window, exact) over the whole array;
        # kept only where the window is that row's own and finite. NaN become 0 first so
        # that no comparison with NaN enters the filter's running order.
        filtered = ndimage.median_filter(np.where(nan, 0.0, values), size=width,
                                         mode="nearest")
        out[rows] = filtered[rows]
    rows = np.flatnonzero(~full)
    if len(rows):
        offsets = np.arange(-half_width, half_width + 1)
        pos = rows[:, None] + offsets[None, :]
        inside = (pos >= first[rows, None]) & (pos <= last[rows, None])
        window = np.where(inside, values[np.clip(pos, 0, n - 1)], np.nan)
        count = np.sum(~np.isnan(window), axis=1)
        ordered = np.sort(window, axis=1)  # NaN sort last
        lo = np.clip((count - 1) // 2, 0, None)
        hi = np.clip(count // 2, 0, width - 1)
        median = (np.take_along_axis(ordered, lo[:, None], 1)[:, 0]
                  + np.take_along_axis(ordered, hi[:, None], 1)[:, 0]) / 2.0
        out[rows] = np.where(count > 0, median, np.nan)
    return out


def windowed_slope(x: np.ndarray, y: np.ndarray, seg_first: np.ndarray, seg_last: np.ndarray,
                   half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slope of y on x over rows with |x_j - x_i| <= half_width in the same
    segment (x non-decreasing within a segment), pairs with NaN y left out.

    Returns
    -------
    (slope, span): the slope (NaN where x has no spread) and max - min of x over the
    window, per row.
    """
    n = len(x)
    slope = np.full(n, np.nan)
    span = np.zeros(n)
    for s in np.flatnonzero(np.diff(seg_first, prepend=-1)):  # each segment's first row
        e = int(seg_last[s]) + 1
        xs, ys = x[s:e], y[s:e]
        lo = np.searchsorted(xs, xs - half_width, side="left")
        hi = np.searchsorted(xs, xs + half_width, side="right")
        span[s:e] = xs[hi - 1] - xs[lo]
        ok = ~np.isnan(ys)
        # sums about the segment's own origin keep the prefix differences well conditioned
        xc = np.where(ok, xs - xs.mean(), 0.0)
        yc = np.where(ok, ys - (ys[ok].mean() if ok.any() else 0.0), 0.0)
        # prefix sums of (count, x, y, xx, xy), one row each, differenced at the window ends
        prefix = np.zeros((5, e - s + 1))
        np.cumsum(np.stack([ok.astype(float), xc, yc, xc * xc, xc * yc]), axis=1,
                  out=prefix[:, 1:])
        m, sx, sy, sxx, sxy = prefix[:, hi] - prefix[:, lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            sxx = sxx - sx * sx / m
            sxy = sxy - sx * sy / m
            slope[s:e] = np.where((m > 1) & (sxx > 0), sxy / sxx, np.nan)
    return slope, span


def fill_within_runs(values: np.ndarray, first: np.ndarray, last: np.ndarray,
                     default: float) -> np.ndarray:
    """NaN replaced by the last finite value before it in its run, else the first after it,
    else ``default``."""
    n = len(values)
    idx = np.arange(n)
    ok = ~np.isnan(values)
    before = np.maximum.accumulate(np.where(ok, idx, -1)) if n else idx
    after = (np.minimum.accumulate(np.where(ok, idx, n)[::-1])[::-1]) if n else idx
    use_before = before >= first
    use_after = ~use_before & (after <= last)
    out = np.full(n, float(default))
    out[use_before] = values[before[use_before]]
    out[use_after] = values[after[use_after]]
    return out


def lead_values(values: np.ndarray, t_s: np.ndarray, seg_last: np.ndarray, lag) -> np.ndarray:
    """values[i + lag] where that row is in the same segment and exactly ``lag`` s later,
    else NaN (rows ordered by time within segments). ``lag`` is an int or an int array."""
    n = len(values)
    j = np.arange(n) + lag
    inside = j <= seg_last
    jj = np.where(inside, j, 0)
    hit = inside & (t_s[jj] - t_s == lag)
    return np.where(hit, values[jj], np.nan)


def vehicle_columns(bus: np.ndarray, vehicles: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-row catalog values (``vehicles[name][bus code]``)."""
    return {name: vehicles[name][bus] for name in VEHICLE_FIELDS}


def clean_component(rows: StagedRows, vehicles: dict[str, np.ndarray], gap_s: float,
                    gps_jump_m: float, altitude_median_window: int, grade_window_m: float,
                    grade_min_span_m: float, max_abs_grade: float, max_lag_s: int
                    ) -> CleanResult:
    """Clean and derive one component's usable rows (the module docstring's rules).

    Parameters
    ----------
    rows : the component's usable staged rows, any order.
    vehicles : catalog column -> array indexed by bus code.
    gap_s .. max_lag_s : the calibration parameters of the same names (s, m, rows, -).

    Raises
    ------
    PipelineError
        An invariant of the result does not hold (internal error).
    """
    order = sort_order(rows)
    srt = rows.take(order)
    trip_start = run_starts(srt.bus, srt.trip)
    repeat = ~trip_start & np.append(False, srt.t_s[1:] == srt.t_s[:-1])
    kept = np.flatnonzero(~repeat)
    first_ts = srt.take(kept)
    start = trip_start[kept]
    excess = gps_jump_excess_m(first_ts, start)
    with np.errstate(invalid="ignore"):
        jump = excess > gps_jump_m
    rejected = np.concatenate([order[np.flatnonzero(repeat)], order[kept[jump]]])
    reasons = (["duplicate timestamp"] * int(repeat.sum())
               + [f"GPS jump ({float(m)!r} m beyond speed)" for m in round_half_away(excess[jump])])

    c = first_ts.take(np.flatnonzero(~jump))
    trip_start = run_starts(c.bus, c.trip)
    dt_prev = np.diff(c.t_s, prepend=np.nan)
    seg_start = trip_start | (dt_prev > gap_s)
    seg_first, seg_last = run_bounds(seg_start)
    trip_first, _ = run_bounds(trip_start)
    seg_id = np.cumsum(seg_start)
    segment = (seg_id - seg_id[trip_first]).astype(np.int32) if len(c) else seg_id

    v, t = c.speed_kmh, c.t_s
    v_prev, v_next = neighbour(v, seg_start, -1), neighbour(v, seg_start, +1)
    t_prev, t_next = neighbour(t, seg_start, -1), neighbour(t, seg_start, +1)
    with np.errstate(invalid="ignore", divide="ignore"):
        dt = np.where(np.isnan(t_next), t, t_next) - np.where(np.isnan(t_prev), t, t_prev)
        central = ((np.where(np.isnan(v_next), v, v_next) - np.where(np.isnan(v_prev), v, v_prev))
                   / np.where(dt == 0, np.nan, dt) / physics.KMH_PER_MPS)
    accel = np.where(np.isnan(c.acceleration_mps2), np.nan_to_num(central, nan=0.0),
                     c.acceleration_mps2)
    step = np.nan_to_num((v + v_prev) / 2.0 / physics.KMH_PER_MPS * (t - t_prev), nan=0.0)
    distance = segmented_cumsum(step, seg_start)

    w = int(altitude_median_window)
    alt_smooth = running_median(c.altitude_m, seg_first, seg_last, w)
    grade_smooth = running_median(c.road_grade, seg_first, seg_last, w)
    slope, span = windowed_slope(distance, alt_smooth, seg_first, seg_last, grade_window_m)
    estimate = np.where(np.isnan(grade_smooth),
                        np.where(span >= grade_min_span_m, slope, np.nan), grade_smooth)
    grade = np.clip(fill_within_runs(estimate, seg_first, seg_last, 0.0),
                    -max_abs_grade, max_abs_grade)

    veh = vehicle_columns(c.bus, vehicles)
    power = physics.tractive_power_kw(v, accel, grade, **veh)
    opmode = fm.opmode_codes(v, accel, power / (veh["mass_kg"] / 1000.0))
    lag_moments = lag_scan_moments(c.trip, np.maximum(power, 0.0), c.fuel_rate_lps, t,
                                   seg_last, max_lag_s)
    result = CleanResult(rows=c, segment=segment, accel_mps2=accel, grade=grade,
                         distance_m=distance, power_kw=power, opmode=opmode, rejected=rejected,
                         reasons=reasons, lag_moments=lag_moments)
    check_clean(result, len(rows))
    return result


def segmented_cumsum(values: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Running sum of ``values`` restarting at every run start (exact per run: each run is
    summed on its own, so the result does not depend on what else is in the array)."""
    out = np.empty(len(values))
    bounds = np.append(np.flatnonzero(start), len(values))
    for s, e in zip(bounds[:-1], bounds[1:], strict=True):
        out[s:e] = np.cumsum(values[s:e])
    return out


LAG_MOMENT_FIELDS = ("n", "mean_p", "mean_f", "c_pp", "c_pf", "c_ff")
"""What :func:`lag_scan_moments` gives per trip and lag: the pairs' count, the means of
max(P, 0) (kW) and of the fuel rate (L/s), and their centred co-moments."""


def lag_scan_moments(trip: np.ndarray, power_pos_kw: np.ndarray, fuel_lps: np.ndarray,
                     t_s: np.ndarray, seg_last: np.ndarray, max_lag_s: int
                     ) -> dict[int, np.ndarray]:
    """Per trip code, the moments of (max(P,0), fuel rate L s later) for L = 0..max_lag_s,
    as an array (max_lag_s + 1, 6) of :data:`LAG_MOMENT_FIELDS` per lag (a row of NaN
    where the trip has no pair at that lag).

    Kept per trip so that the lag can be chosen on the calibration trips alone (the split
    is drawn after every file is cleaned). Pairs are row i and row i + L of one segment
    (segments lie within trips), exactly L s apart: the pairs :func:`lead_values` finds.
    """
    n = len(trip)
    codes = np.unique(trip)
    table = np.full((len(codes), max_lag_s + 1, len(LAG_MOMENT_FIELDS)), np.nan)
    index = np.arange(n)
    for lag in range(max_lag_s + 1):
        m = max(n - lag, 0)
        hit = np.flatnonzero((index[lag:] <= seg_last[:m]) & (t_s[lag:] - t_s[:m] == lag))
        if not len(hit):
            continue
        # a trip's rows are contiguous (rows ordered by bus, trip, time): per-trip sums are
        # sums over runs (two passes: means, then centred products)
        code = trip[hit]
        starts = np.flatnonzero(np.append(True, code[1:] != code[:-1]))
        count = np.diff(np.append(starts, len(hit)))
        p, f = power_pos_kw[hit], fuel_lps[hit + lag]
        mp = np.add.reduceat(p, starts) / count
        mf = np.add.reduceat(f, starts) / count
        dp, df = p - np.repeat(mp, count), f - np.repeat(mf, count)
        table[np.searchsorted(codes, code[starts]), lag] = np.column_stack([
            count, mp, mf, np.add.reduceat(dp * dp, starts), np.add.reduceat(dp * df, starts),
            np.add.reduceat(df * df, starts)])
    return {c: table[i] for i, c in enumerate(codes.tolist())}


def check_clean(result: CleanResult, n_input: int) -> None:
    """Invariants of a cleaned component: every input row is clean or rejected once, time
    strictly increases within a trip, grade is within bounds.

    Raises
    ------
    PipelineError
        An invariant does not hold (a bug, never bad input).
    """
    c = result.rows
    if len(c) + len(result.rejected) != n_input or len(result.reasons) != len(result.rejected):
        raise PipelineError(f"cleaning lost rows: {n_input} in, {len(c)} clean + "
                            f"{len(result.rejected)} rejected (internal error)")
    same_trip = ~run_starts(c.bus, c.trip)[1:]
    if np.any(same_trip & (np.diff(c.t_s) <= 0)):
        raise PipelineError("cleaned rows are not unique per (bus, trip, time) (internal error)")
    for name in ("accel_mps2", "grade", "distance_m", "power_kw"):
        if not np.all(np.isfinite(getattr(result, name))):
            raise PipelineError(f"cleaning produced a non-finite {name} (internal error)")
