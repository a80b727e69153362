r"""Eco-CACC speed advice for a bus approaching a signalized intersection (study.md section 3).

A pure library: no I/O, no DuckDB. The vehicle equations are those of :mod:`pipeline.physics`
(equations 1-3 and 9) and the fuel rate that of :mod:`pipeline.fuel_model` (equation 8); this
module only composes them into speed profiles and searches over the advice parameters.

Units
-----
The physics functions take speed ``u`` in **km/h**; this module integrates kinematics in
**m/s** (``v = u / 3.6``) and converts at every call (``u = 3.6 v``). Distances are m, times s,
accelerations m/s^2, power kW, fuel rate L/s, fuel totals mL (``1000 *`` litres).
``d_up / t_r`` is a speed in m/s; ``3.6 * d_up / t_r`` is km/h.

Geometry and signal
-------------------
Position ``s`` (m) is measured from the zone entry: the zone runs from ``s = 0`` (``d_up``
upstream of the stop line) to ``s = D = d_up + d_down``; the stop line is at ``s = d_up``.
The bus enters at ``t = 0`` with speed ``v0``. ``time_to_green_s = t_r``:

* ``t_r > 0``: red now, green from ``t_r`` on (the green is assumed long enough to pass).
* ``t_r = 0``: green now. ``green_remaining_s = t_g`` (optional, default: the green lasts) is the
  time left on it; ``red_duration_s = t_red`` (optional) the red that follows. A strategy that
  reaches the line by ``t_g`` with its green behaviour passes (case ``'green_pass'``);
  otherwise it cannot cross before ``t_g`` anyway, so the approach is planned as a red one with
  ``t_r' = t_g + t_red`` (infeasible if ``t_red`` is not given). ``green_remaining_s`` and
  ``red_duration_s`` are ignored when ``t_r > 0``.

Equations as implemented
------------------------
Every phase is a sequence of steps of constant acceleration ``a_k`` from a sample
``(t_k, s_k, v_k)`` over ``h_k <= dt`` (``dt`` = 0.1 s)::

    v_{k+1} = v_k + a_k h_k                                                          [m/s]
    s_{k+1} = s_k + v_k h_k + a_k h_k^2 / 2                                            [m]

The last step of a phase is cut so that the phase ends exactly at its target speed, distance
or time (``h = (v* - v_k) / a_k``, ``h = 2 ds / (v_k + sqrt(v_k^2 + 2 a_k ds))``,
``h = t* - t_k``).

* Dynamics phase at throttle ``f_p`` (equation 1, explicit Euler)::

      a_k = dynamics_accel_mps2(vehicle, 3.6 v_k, f_p, G) = (F(u_k) - R(u_k)) / m  [m/s^2]

  so no step accelerates faster than the dynamics model allows (``a_k`` *is* that limit).
  All trajectories of one throttle share one reference Euler orbit from rest,
  ``u_0 = 0, u_{j+1} = u_j + a(u_j) dt``: a phase starting at ``v`` with
  ``u_{k-1} <= v < u_k`` takes one Euler step from ``v`` of the length that lands on ``u_k``
  (two steps, the first of ``dt``, when that length would exceed ``dt``), then the orbit's
  ``dt`` steps, then the cut last step. Time, distance and fuel of a phase are differences
  of the orbit's cumulative sums, so the optimiser evaluates any number of candidates at the
  cost of a few array look-ups; the profiles returned are the same steps sample by sample.
  (Compared with an Euler grid started at ``v`` itself this moves the step boundaries, not
  the order of the scheme: totals agree to ~1e-4.)
* Constant-deceleration phase (``a > 0`` given): ``a_k = -a``, samples ``k dt`` from the
  phase start, evaluated on a flat (trajectory x step) layout for all candidates at once.
* Cruise: ``a_k = 0``, samples every ``dt``.

Fuel (equations 9 and 8), left rectangle rule on every step::

    P_k   = vehicle_power_kw(vehicle, 3.6 v_k, a_k, G)                                 [kW]
    FC_k  = a0 + a1 P_k + a2 P_k^2 if P_k >= 0 else a0                                [L/s]
    fuel  = 1000 * sum_k FC_k h_k                                                      [mL]

A returned :class:`Profile` holds the step-start samples plus one final sample at the exit
(whose ``accel_mps2`` is 0 and whose ``fuel_rate_lps`` is the exit cruise rate; it does not
enter the sum), so ``fuel_ml == 1000 * sum(fuel_rate_lps[:-1] * diff(time_s))``. Samples are
at most ``dt`` apart; phase boundaries add shorter intervals.

Case 2 closed form (constant deceleration ``a`` from ``v0`` to ``v_c``, then cruise, reaching
the line exactly at ``t_r``): with ``w = v0 - v_c`` (m/s) and decel time ``t_d = w / a``,
``d_up = (v0^2 - v_c^2) / (2a) + v_c (t_r - t_d)`` reduces to the quadratic::

    w^2 - 2 a t_r w + 2 a (v0 t_r - d_up) = 0
    w = a t_r - sqrt((a t_r)^2 - 2 a (v0 t_r - d_up))         (the root with t_d <= t_r)
      = 2 a (v0 t_r - d_up) / (a t_r + sqrt(...))             (form used: no cancellation)

feasible when the discriminant is >= 0 and ``0 <= w <= v0`` (so ``v_c >= 0``, ``t_d <= t_r``
and the deceleration distance ``(v0^2 - v_c^2) / (2a) <= d_up``), and ``v_c <= u_f``. The
feasible decelerations are exactly ``a >= a_lo`` with ``a_lo = 2 (v0 t_r - d_up) / t_r^2`` if
``v0 t_r < 2 d_up`` (slow down during the whole red) else ``a_lo = v0^2 / (2 d_up)`` (able to
stop at the line); see :func:`case2_min_decel_mps2`.

Cases (column ``case``, a string)
---------------------------------
Let ``T_hold`` be the time to reach the line holding ``min(v0, u_f)`` (a bus above the limit
first slows to ``u_f`` at the comfortable rate ``b``, :func:`hold_arrival_time_s`).

* ``'green_pass'``: green now and the strategy's green behaviour reaches the line in time. For
  Eco-CACC it is case 1 with ``t_r -> 0``, i.e. ``u_c = u_f`` reached at throttle 0.6.
* ``'1'``: red and ``T_hold >= t_r``: the bus needs not slow. Eco-CACC cruises at
  ``u_c = min(d_up / t_r, u_f)``, reached at throttle 0.6 with the dynamics model (``u_c >=
  min(v0, u_f)`` here: accelerating only delays arrival, so the line is never crossed on red);
  a bus above the limit slows to ``u_f`` at ``b``. After the line it accelerates at throttle
  0.6 to ``u_f`` and cruises to ``D``. ``u_c < v0`` with ``v0 <= u_f`` means ``v0 t_r > d_up``:
  holding speed would reach the line on red, which is case 2, solved by the optimiser (simply
  decelerating to ``d_up / t_r`` would arrive early).
* ``'2'``: red and ``T_hold < t_r``: must slow. Candidate plan for ``(a, f_p)``: decelerate
  at ``a`` to the closed-form ``v_c``, cruise to the line, reached at ``t_r``, accelerate at
  ``f_p`` (dynamics model) to ``u_f``, cruise to ``D``. Eco-CACC enumerates the grid
  (:class:`CandidateGrid`; default ``a`` = 0.1, 0.2, ..., 5.9 m/s^2 x ``f_p`` = 0.40, 0.45, ...,
  0.80), plus the boundary ``a_lo (1 + 1e-9)``, then refines ``a`` around the best in 2 rounds
  of 8 evenly spaced values between its evaluated neighbours (all ``f_p`` each time), and keeps
  the feasible candidate of least fuel (ties: the first evaluated). The refinement matters:
  with the bus models the optimum is often just above ``a_lo``, where ``v_c`` grows like
  ``sqrt(a - a_lo)``; the plain 0.1 m/s^2 grid then misses by up to ~1 % of the zone fuel,
  the refined search by < 0.02 mL against a 0.005 m/s^2 x 0.025 grid.
* ``'infeasible'``: ``feasible`` is False and ``reason`` says why (negative or missing inputs,
  no deceleration <= 5.9 m/s^2 avoids the red, the green ends and no red duration is given,
  the throttle cannot reach the target speed). No profile is returned then.

The case is decided per strategy from the same rule (only the green-pass check depends on the
strategy's throttle), so rows of different strategies of one approach normally agree.

Comparison strategies
---------------------
* ``'base'``: a reactive driver. Holds ``min(v0, u_f)`` (slowing to ``u_f`` at ``b`` = 1.5
  m/s^2 if above); on red it brakes at ``b`` starting just in time to stop at the line (harder,
  ``v0^2 / (2 d_up)``, if ``b`` cannot stop it in ``d_up``; infeasible above 5.9 m/s^2 unless
  holding speed already arrives after green), waits; at green (wherever it is) it accelerates
  at throttle 0.5 to ``u_f`` and cruises to ``D``. (A bus entering at rest on red waits
  where it is.)
* ``'glosa'``: plain green-light optimal speed advisory. Advice ``u = d_rem / t_rem`` capped at
  ``u_f``. In case 1 the bus goes to ``min(d_up / t_r, u_f)`` at throttle 0.5; in case 2 it
  decelerates at ``b`` while above the advice, which is the case-2 closed form with ``a = b``
  (``max(b, a_lo)`` when ``b`` is too gentle), arriving exactly at green. After the line:
  throttle 0.5 to ``u_f``.

Comparison conventions
----------------------
* Every profile covers exactly the zone ``[0, d_up + d_down]`` (to ~1e-9 m), starting from the
  same state (``v0`` at ``t = 0``) and leaving it at ``u_f``: a plan (or a case-2 candidate)
  that has not reached ``u_f`` by the end of the zone is infeasible (reason given), since its
  lower exit speed would make it look cheaper. With the default ``d_down`` (the distance from
  0 to ``u_f`` at throttle 0.3, :func:`default_d_down_m`) every plan on a level road reaches
  ``u_f``, since all post-line throttles are >= 0.4. So fuel totals are compared for the same
  distance and the same entry and exit states.
* No idle tail and no common time horizon is added: the strategy that leaves earlier is at
  ``u_f`` at the exit, not idling, so padding its time with ``a0`` (or with cruising, which
  would add distance) would misstate it. Time differences are reported separately.
* ``travel_time_s`` is the time to cover the zone (entry to exit). As the exit speed is common
  the differences between strategies are differences in delay.
* ``stops``: number of times the speed falls below ``stop_speed_kmh`` (1 km/h) from above.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline.fuel_model import QuadraticFuelModel
from pipeline.physics import KMH_PER_MPS, Vehicle, dynamics_accel_mps2, vehicle_power_kw

MAX_DECEL_MPS2 = 5.9
"""Largest deceleration the advisor may ask for, m/s^2 (study.md section 3)."""
THROTTLE_RANGE = (0.4, 0.8)
"""Range of the case-2 pull-away throttle f_p (study.md section 3)."""
STRATEGIES = ("eco_cacc", "base", "glosa")
"""Strategy names, as written in the ``strategy`` column."""
EVAL_COLUMNS = (
    "initial_speed_kmh", "time_to_green_s", "d_up_m", "d_down_m", "strategy", "case",
    "decel_mps2", "throttle", "fuel_ml", "travel_time_s", "stops", "feasible", "reason",
)
"""Columns of the frames returned here, in the order of the warehouse table ``eco_cacc_eval``
(``feasible`` and ``reason`` last). ``green_remaining_s`` and ``red_duration_s`` are appended
only when they were given."""

_TIME_TOL_S = 1e-9
"""Slack on time comparisons (arrival vs. green), s."""
_BOUNDARY_MARGIN = 1e-9
"""Relative margin above a_lo for the boundary candidate (keeps the discriminant >= 0)."""
_LINE_GUARD_S = 1e-6
"""A plan reaching the line more than this before green is rejected (never expected)."""


@dataclass(frozen=True)
class AdvisorSettings:
    """Fixed parameters of the advisor and of the comparison strategies.

    Attributes
    ----------
    dt_s : float
        Simulation step, s.
    max_decel_mps2 : float
        Largest deceleration anyone may use, m/s^2.
    case1_throttle : float
        Eco-CACC throttle of case 1 and of the green pass (before and after the line).
    d_down_throttle : float
        Throttle defining the default ``d_down`` (0 to ``u_f``).
    comfort_decel_mps2 : float
        ``b``: base braking, GLOSA deceleration, and slowing to the limit, m/s^2.
    typical_throttle : float
        Pull-away throttle of the base driver and of GLOSA.
    stop_speed_kmh : float
        A stop is counted when the speed falls below this, km/h.
    max_steps : int
        Safety bound on the number of steps of one phase.
    chunk_candidates : int
        Candidates simulated together by the vectorised optimiser (memory / speed trade-off).
    """

    dt_s: float = 0.1
    max_decel_mps2: float = MAX_DECEL_MPS2
    case1_throttle: float = 0.6
    d_down_throttle: float = 0.3
    comfort_decel_mps2: float = 1.5
    typical_throttle: float = 0.5
    stop_speed_kmh: float = 1.0
    max_steps: int = 100_000
    chunk_candidates: int = 32768

    def __post_init__(self):
        if not (np.isfinite(self.dt_s) and 0.0 < self.dt_s <= 1.0):
            raise ValueError(f"dt_s must be in (0, 1] s, got {self.dt_s!r}")
        if not 0.0 < self.max_decel_mps2 <= MAX_DECEL_MPS2:
            raise ValueError(f"max_decel_mps2 must be in (0, {MAX_DECEL_MPS2}]")
        if not 0.0 < self.comfort_decel_mps2 <= self.max_decel_mps2:
            raise ValueError("comfort_decel_mps2 must be in (0, max_decel_mps2]")
        for name in ("case1_throttle", "d_down_throttle", "typical_throttle"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {value!r}")
        if not self.stop_speed_kmh >= 0.0:
            raise ValueError("stop_speed_kmh must be >= 0")
        if self.max_steps < 1 or self.chunk_candidates < 1:
            raise ValueError("max_steps and chunk_candidates must be >= 1")


DEFAULT_SETTINGS = AdvisorSettings()


@dataclass(frozen=True)
class CandidateGrid:
    """The (a, f_p) grid enumerated in case 2.

    Attributes
    ----------
    decel_mps2 : tuple of float
        Decelerations a, each in (0, 5.9] m/s^2.
    throttle : tuple of float
        Throttles f_p, each in [0.4, 0.8].
    include_boundary : bool
        Also try, per approach, the gentlest feasible deceleration ``a_lo (1 + 1e-9)``
        (:func:`case2_min_decel_mps2`) when it is <= 5.9 m/s^2. The fuel optimum often lies
        on that constraint (slow down during the whole red), between grid points.
    refine_rounds : int
        Rounds of local refinement of a around the best candidate (0: the grid only).
    refine_points : int
        Decelerations tried per round, evenly spaced strictly between the best a and its
        evaluated neighbours (every f_p of the grid is tried with each).
    """

    decel_mps2: tuple[float, ...]
    throttle: tuple[float, ...]
    include_boundary: bool = True
    refine_rounds: int = 2
    refine_points: int = 8

    def __post_init__(self):
        if int(self.refine_rounds) != self.refine_rounds or self.refine_rounds < 0:
            raise ValueError("refine_rounds must be an integer >= 0")
        if int(self.refine_points) != self.refine_points or self.refine_points < 1:
            raise ValueError("refine_points must be an integer >= 1")
        object.__setattr__(self, "refine_rounds", int(self.refine_rounds))
        object.__setattr__(self, "refine_points", int(self.refine_points))
        object.__setattr__(self, "include_boundary", bool(self.include_boundary))
        a = np.asarray(self.decel_mps2, dtype=float)
        f = np.asarray(self.throttle, dtype=float)
        if a.ndim != 1 or a.size == 0 or f.ndim != 1 or f.size == 0:
            raise ValueError("the grid needs at least one deceleration and one throttle")
        if not (np.all(np.isfinite(a)) and np.all(a > 0.0) and np.all(a <= MAX_DECEL_MPS2)):
            raise ValueError(f"grid decelerations must be in (0, {MAX_DECEL_MPS2}] m/s^2")
        lo, hi = THROTTLE_RANGE
        if not (np.all(np.isfinite(f)) and np.all(f >= lo - 1e-12) and np.all(f <= hi + 1e-12)):
            raise ValueError(f"grid throttles must be in [{lo}, {hi}]")
        object.__setattr__(self, "decel_mps2", tuple(float(x) for x in np.unique(a)))
        object.__setattr__(self, "throttle", tuple(float(x) for x in np.unique(f)))

    @classmethod
    def regular(cls, decel_step_mps2: float = 0.1, throttle_step: float = 0.05,
                max_decel_mps2: float = MAX_DECEL_MPS2,
                include_boundary: bool = True, refine_rounds: int = 2,
                refine_points: int = 8) -> CandidateGrid:
        """A regular grid: a = step, 2 step, ... up to and including ``max_decel_mps2``.

        Parameters
        ----------
        decel_step_mps2 : float
            Spacing of a, m/s^2.
        throttle_step : float
            Spacing of f_p over [0.4, 0.8].
        max_decel_mps2 : float
            Largest a (always included).
        include_boundary, refine_rounds, refine_points
            See the class attributes.
        """
        if not (np.isfinite(decel_step_mps2) and decel_step_mps2 > 0.0):
            raise ValueError("decel_step_mps2 must be > 0")
        if not (np.isfinite(throttle_step) and throttle_step > 0.0):
            raise ValueError("throttle_step must be > 0")
        n_a = int(np.floor(max_decel_mps2 / decel_step_mps2 + 1e-9))
        a = np.round(decel_step_mps2 * np.arange(1, n_a + 1), 12)
        a = np.unique(np.append(a[a < max_decel_mps2 - 1e-12], max_decel_mps2))
        lo, hi = THROTTLE_RANGE
        n_f = int(np.floor((hi - lo) / throttle_step + 1e-9))
        f = np.round(lo + throttle_step * np.arange(n_f + 1), 12)
        f = np.unique(np.append(f[f < hi - 1e-12], hi))
        return cls(tuple(a), tuple(f), include_boundary, refine_rounds, refine_points)

    @property
    def size(self) -> int:
        """Number of (a, f_p) candidates."""
        return len(self.decel_mps2) * len(self.throttle)


DEFAULT_GRID = CandidateGrid.regular()
"""59 decelerations (0.1 ... 5.9 m/s^2) x 9 throttles (0.40 ... 0.80)."""


@dataclass(frozen=True)
class Approach:
    """One approach to the intersection (inputs are checked when evaluated, not here).

    Attributes
    ----------
    initial_speed_kmh : float
        Speed at the zone entry, km/h.
    time_to_green_s : float
        t_r, s (0 = green now).
    d_up_m : float
        Entry to stop line, m.
    d_down_m : float or None
        Stop line to zone exit, m; None: :func:`default_d_down_m`.
    speed_limit_kmh : float
        u_f, km/h.
    grade : float
        Constant grade, rise/run.
    green_remaining_s : float or None
        Green left when ``time_to_green_s == 0``; None: the green lasts.
    red_duration_s : float or None
        Red after that green; None: unknown.
    """

    initial_speed_kmh: float
    time_to_green_s: float
    d_up_m: float
    d_down_m: float | None = None
    speed_limit_kmh: float = 65.0
    grade: float = 0.0
    green_remaining_s: float | None = None
    red_duration_s: float | None = None


@dataclass(frozen=True)
class Profile:
    """A speed profile (read-only arrays of equal length).

    ``time_s`` and ``distance_m`` (from the zone entry) of each sample; ``speed_kmh`` there;
    ``accel_mps2`` and ``fuel_rate_lps`` of the step that starts there (the last sample is the
    exit: acceleration 0, exit cruise rate, not integrated).
    """

    time_s: np.ndarray
    distance_m: np.ndarray
    speed_kmh: np.ndarray
    accel_mps2: np.ndarray
    fuel_rate_lps: np.ndarray

    def __post_init__(self):
        for name in ("time_s", "distance_m", "speed_kmh", "accel_mps2", "fuel_rate_lps"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def fuel_ml(self) -> float:
        """Total fuel, mL: left rectangle rule, as the optimiser integrates it."""
        return float(1000.0 * np.sum(self.fuel_rate_lps[:-1] * np.diff(self.time_s)))

    def to_frame(self) -> pd.DataFrame:
        """The profile as a DataFrame (one row per sample)."""
        return pd.DataFrame({"time_s": self.time_s, "distance_m": self.distance_m,
                             "speed_kmh": self.speed_kmh, "accel_mps2": self.accel_mps2,
                             "fuel_rate_lps": self.fuel_rate_lps})


@dataclass(frozen=True)
class ApproachResult:
    """Outcome of one strategy on one approach.

    Attributes
    ----------
    feasible : bool
        False: nothing below is meaningful except ``reason`` (and ``case == 'infeasible'``).
    reason : str
        Why infeasible; '' otherwise.
    strategy : str
        'eco_cacc', 'base' or 'glosa'.
    case : str
        'green_pass', '1', '2' or 'infeasible' (module docstring).
    decel_mps2 : float
        Deceleration used (case 2 a, base braking, or slowing to the limit); NaN if none.
    throttle : float
        Throttle of every dynamics-model phase of the profile.
    cruise_speed_kmh : float
        Cruise speed before the line (u_c; held speed for base), km/h.
    fuel_ml : float
        Fuel over the zone, mL.
    travel_time_s : float
        Time to cover the zone, s.
    stops : int
        Number of stops.
    d_down_m : float
        Zone length downstream of the line actually used, m.
    time_to_green_s : float
        Green time the plan is built for (t_g + t_red after a missed green), s.
    stop_line_time_s : float
        When the bus passes the stop line (a bus stopped at it: when it pulls away), s.
    profile : Profile or None
        The speed profile (None when infeasible).
    """

    feasible: bool
    reason: str
    strategy: str
    case: str
    decel_mps2: float = float("nan")
    throttle: float = float("nan")
    cruise_speed_kmh: float = float("nan")
    fuel_ml: float = float("nan")
    travel_time_s: float = float("nan")
    stops: int = 0
    d_down_m: float = float("nan")
    time_to_green_s: float = float("nan")
    stop_line_time_s: float = float("nan")
    profile: Profile | None = field(default=None, repr=False)


# --------------------------------------------------------------------------- closed forms


def case1_cruise_speed_kmh(time_to_green_s, d_up_m, speed_limit_kmh):
    """Case-1 cruise speed u_c = min(d_up / t_r, u_f), km/h.

    ``d_up / t_r`` is m/s and is multiplied by 3.6; ``t_r = 0`` gives ``u_f``.

    Parameters
    ----------
    time_to_green_s : float or array
        t_r, s (>= 0).
    d_up_m : float or array
        Distance to the stop line, m (> 0).
    speed_limit_kmh : float or array
        u_f, km/h.
    """
    t_r = np.asarray(time_to_green_s, dtype=float)
    d_up = np.asarray(d_up_m, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        arrival_kmh = np.where(t_r > 0.0, KMH_PER_MPS * d_up / np.where(t_r > 0, t_r, 1.0),
                               np.inf)
    return np.minimum(arrival_kmh, np.asarray(speed_limit_kmh, dtype=float))


def _case2_decel_mps(v0, t_r, d_up, a):
    """Speed drop w = v0 - v_c (m/s) of the case-2 closed form and its feasibility."""
    with np.errstate(divide="ignore", invalid="ignore"):
        c = 2.0 * a * (v0 * t_r - d_up)
        at = a * t_r
        disc = at * at - c
        w = np.maximum(c / (at + np.sqrt(np.maximum(disc, 0.0))), 0.0)
        ok = (disc >= 0.0) & (c >= 0.0) & (w <= v0) & (t_r > 0.0) & (a > 0.0) & np.isfinite(w)
    return w, ok


@dataclass(frozen=True)
class Case2Plan:
    """Closed-form case-2 plan (arrays, NaN where infeasible).

    Attributes
    ----------
    cruise_speed_kmh : u_c, km/h.
    decel_time_s : t_d = (v0 - v_c) / a, s.
    decel_distance_m : (v0^2 - v_c^2) / (2 a), m.
    cruise_time_s : t_r - t_d, s.
    feasible : bool array.
    """

    cruise_speed_kmh: np.ndarray
    decel_time_s: np.ndarray
    decel_distance_m: np.ndarray
    cruise_time_s: np.ndarray
    feasible: np.ndarray


def case2_plan(initial_speed_kmh, time_to_green_s, d_up_m, decel_mps2) -> Case2Plan:
    """Case 2 in closed form: decelerate at a to u_c, cruise, reach the line exactly at t_r.

    Parameters
    ----------
    initial_speed_kmh : float or array
        u0, km/h.
    time_to_green_s : float or array
        t_r, s.
    d_up_m : float or array
        d_up, m.
    decel_mps2 : float or array
        a > 0, m/s^2.

    Returns
    -------
    Case2Plan
        Broadcast arrays; ``feasible`` is False (and the rest NaN) where no such plan exists:
        ``v0 t_r < d_up`` (no need to slow), discriminant < 0 (``a`` too gentle to shed the
        early arrival), ``v_c < 0`` (the bus would have to stop before the line), ``t_r <= 0``
        or ``a <= 0``.
    """
    v0 = np.asarray(initial_speed_kmh, dtype=float) / KMH_PER_MPS
    t_r = np.asarray(time_to_green_s, dtype=float)
    d_up = np.asarray(d_up_m, dtype=float)
    a = np.asarray(decel_mps2, dtype=float)
    w, ok = _case2_decel_mps(v0, t_r, d_up, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_d = w / a
        d_d = w * (2.0 * v0 - w) / (2.0 * a)
    nan = np.nan
    return Case2Plan(cruise_speed_kmh=np.where(ok, (v0 - w) * KMH_PER_MPS, nan),
                     decel_time_s=np.where(ok, t_d, nan),
                     decel_distance_m=np.where(ok, d_d, nan),
                     cruise_time_s=np.where(ok, t_r - t_d, nan),
                     feasible=np.asarray(ok))


def case2_min_decel_mps2(initial_speed_kmh, time_to_green_s, d_up_m):
    """Gentlest deceleration a_lo of a feasible case-2 plan, m/s^2.

    ``2 (v0 t_r - d_up) / t_r^2`` (decelerate during the whole red) if ``v0 t_r < 2 d_up``,
    else ``v0^2 / (2 d_up)`` (able to stop at the line); every ``a >= a_lo`` is feasible.
    """
    v0 = np.asarray(initial_speed_kmh, dtype=float) / KMH_PER_MPS
    t_r = np.asarray(time_to_green_s, dtype=float)
    d_up = np.asarray(d_up_m, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        whole_red = 2.0 * (v0 * t_r - d_up) / (t_r * t_r)
        stop = v0 * v0 / (2.0 * d_up)
    return np.where(v0 * t_r < 2.0 * d_up, whole_red, stop)


def hold_arrival_time_s(initial_speed_kmh, d_up_m, speed_limit_kmh,
                        decel_mps2=DEFAULT_SETTINGS.comfort_decel_mps2):
    """Time to reach the stop line holding min(v0, u_f), s.

    A bus above the limit first slows to u_f at ``decel_mps2`` (possibly past the line).
    """
    v0 = np.asarray(initial_speed_kmh, dtype=float) / KMH_PER_MPS
    d_up = np.asarray(d_up_m, dtype=float)
    u_f = np.asarray(speed_limit_kmh, dtype=float) / KMH_PER_MPS
    b = np.asarray(decel_mps2, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        held = np.where(v0 > 0.0, d_up / v0, np.inf)
        d_slow = (v0 * v0 - u_f * u_f) / (2.0 * b)
        disc = np.maximum(v0 * v0 - 2.0 * b * d_up, 0.0)
        within = 2.0 * d_up / (v0 + np.sqrt(disc))
        slowed = (v0 - u_f) / b + (d_up - d_slow) / u_f
    over = np.where(d_slow >= d_up, within, slowed)
    return np.where(v0 > u_f, over, held)


# --------------------------------------------------------------------------- step engine


@dataclass(frozen=True)
class _Ctx:
    vehicle: Vehicle
    fuel_model: object
    grade: float
    settings: AdvisorSettings
    orbits: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def dt(self) -> float:
        return self.settings.dt_s


@dataclass(frozen=True)
class _State:
    """A batch of trajectories: time s, position m, speed m/s, fuel L, stops, still valid."""

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    fuel: np.ndarray
    stops: np.ndarray
    ok: np.ndarray

    @classmethod
    def start(cls, v0) -> _State:
        v0 = np.array(v0, dtype=float, ndmin=1)
        n = v0.size
        return cls(np.zeros(n), np.zeros(n), v0, np.zeros(n), np.zeros(n, dtype=np.int64),
                   np.ones(n, dtype=bool))

    def take(self, index) -> _State:
        return _State(self.t[index], self.s[index], self.v[index], self.fuel[index],
                      self.stops[index], self.ok[index])


class _Recorder:
    """Collects the step-start samples of a single trajectory."""

    def __init__(self):
        self._parts: list[tuple[np.ndarray, ...]] = []

    def add(self, t, s, v, a, rate):
        self._parts.append(tuple(np.array(x, dtype=float, ndmin=1) for x in (t, s, v, a, rate)))

    def extend(self, other: _Recorder):
        self._parts.extend(other._parts)

    def profile(self, ctx: _Ctx, final: _State) -> Profile:
        rate_end = _rate_lps(ctx, final.v * KMH_PER_MPS, 0.0)
        self.add(final.t, final.s, final.v, np.zeros(1), rate_end)
        cols = [np.concatenate([p[i] for p in self._parts]) for i in range(5)]
        return Profile(time_s=cols[0], distance_m=cols[1], speed_kmh=cols[2] * KMH_PER_MPS,
                       accel_mps2=cols[3], fuel_rate_lps=cols[4])


def _rate_lps(ctx: _Ctx, speed_kmh, accel_mps2):
    """Fuel rate (L/s) of steps starting at these speeds (km/h) and accelerations (m/s^2):
    equation 8 of equation 9's power, or, for a model rated by speed (:class:`_AtRest`),
    its own rate; a model with a rate at rest (:class:`RestRateFuelModel`) charges that
    rate to the steps starting below :data:`REST_SPEED_KMH`."""
    by_speed = getattr(ctx.fuel_model, "rate_by_speed_lps", None)
    if by_speed is not None:
        return by_speed(speed_kmh)
    rate = ctx.fuel_model.fuel_rate_lps(vehicle_power_kw(ctx.vehicle, speed_kmh, accel_mps2,
                                                         ctx.grade))
    at_rest = getattr(ctx.fuel_model, "rest_lps", None)
    if at_rest is None:
        return rate
    return np.where(np.asarray(speed_kmh, dtype=float) < REST_SPEED_KMH, at_rest, rate)


def _as_batch(n, *values):
    return [np.broadcast_to(np.asarray(x, dtype=float), (n,)) for x in values]


def _time_to_cover(v, acc, remaining):
    """Time to cover ``remaining`` m from speed v at constant acc (inf if never)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = v * v + 2.0 * acc * remaining
        denom = v + np.sqrt(np.maximum(disc, 0.0))
        h = 2.0 * remaining / denom
    never = ~np.isfinite(remaining) | (disc < 0.0) | (denom <= 0.0)
    return np.where(never, np.inf, np.maximum(h, 0.0))


def _ramp(ctx: _Ctx, st: _State, v_target, throttle, decel, t_limit=np.inf, s_limit=np.inf,
          rec: _Recorder | None = None) -> _State:
    """Change speed towards ``v_target`` (m/s) until it, ``t_limit`` or ``s_limit`` is reached.

    Below the target the dynamics model accelerates at ``throttle`` (:func:`_accelerate`);
    above it the bus slows at the constant ``decel`` m/s^2 (:func:`_decelerate`). A
    trajectory that cannot accelerate (dynamics acceleration <= 0) is marked not ok.
    """
    n = st.v.size
    vt, thr, dec, tl, sl = _as_batch(n, v_target, throttle, decel, t_limit, s_limit)
    t, s, v, fuel, ok = st.t.copy(), st.s.copy(), st.v.copy(), st.fuel.copy(), st.ok.copy()
    pending = ok & (t < tl) & (s < sl)
    for mask, runner in ((pending & (v > vt), _decelerate), (pending & (v < vt), _accelerate)):
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            continue
        rate = dec[idx] if runner is _decelerate else thr[idx]
        out = runner(ctx, t[idx], s[idx], v[idx], vt[idx], rate, tl[idx], sl[idx], rec)
        t[idx], s[idx], v[idx] = out[0], out[1], out[2]
        fuel[idx] = fuel[idx] + out[3]
        ok[idx] = out[4]
    thr_stop = ctx.settings.stop_speed_kmh / KMH_PER_MPS
    stops = st.stops + ((st.v >= thr_stop) & (v < thr_stop) & ok)
    return _State(t, s, v, fuel, stops, ok)


def _decelerate(ctx, t, s, v, vt, decel, tl, sl, rec):
    """Constant deceleration ``decel`` from v to vt, limited by tl and sl (closed form).

    The end time ``T`` is exact; the fuel is the left rectangle sum over the samples
    ``k dt`` (k = 0 .. K-1, last step ``T - (K-1) dt``), evaluated for all trajectories at
    once on a flat (trajectory, step) layout.
    """
    dt = ctx.dt
    with np.errstate(divide="ignore", invalid="ignore"):
        h_v = (v - vt) / decel
    h_t = tl - t
    h_s = _time_to_cover(v, -decel, sl - s)
    dur = np.maximum(np.minimum(np.minimum(h_v, h_t), h_s), 0.0)
    ok = np.isfinite(dur)
    dur = np.where(ok, dur, 0.0)
    k_steps = np.where(dur > 0.0, np.ceil(dur / dt - 1e-9), 0.0).astype(np.int64)
    k_steps = np.where(dur > 0.0, np.maximum(k_steps, 1), 0)
    grp = np.repeat(np.arange(v.size), k_steps)
    k = np.arange(grp.size) - np.repeat(np.cumsum(k_steps) - k_steps, k_steps)
    tk = k * dt
    a_g = decel[grp]
    vk = v[grp] - a_g * tk
    last = k_steps[grp] - 1
    hk = np.where(k < last, dt, dur[grp] - last * dt)
    acc = -a_g
    rate = np.broadcast_to(_rate_lps(ctx, vk * KMH_PER_MPS, acc), vk.shape)
    fuel = np.bincount(grp, weights=rate * hk, minlength=v.size)
    if rec is not None and grp.size:
        rec.add(t[grp] + tk, s[grp] + v[grp] * tk - 0.5 * a_g * tk * tk, vk, acc, rate)
    v_end = np.maximum(np.where(dur == h_v, vt, v - decel * dur), 0.0)
    s_end = np.where(dur == h_s, sl, s + v * dur - 0.5 * decel * dur * dur)
    t_end = np.where(dur == h_t, tl, t + dur)
    return t_end, s_end, v_end, fuel, ok


_ORBIT_CACHE: dict = {}
_ORBIT_CACHE_MAX = 512


def _kinematic_orbit(vehicle: Vehicle, grade: float, dt: float, throttle: float, top: float,
                     max_steps: int):
    """Euler orbit of equation (1) from rest at ``throttle``, up to ``top`` m/s (memoised).

    Returns ``(u, a)``: node speeds (m/s, strictly increasing, ``u[0] = 0``) and the
    dynamics acceleration at each node (m/s^2); node ``j`` is reached at ``j * dt``. The orbit
    ends at the first node >= ``top`` or where the throttle cannot accelerate any more.
    """
    key = (vehicle, float(grade), float(dt), float(throttle))
    hit = _ORBIT_CACHE.get(key)
    if hit is not None and (hit[0][-1] >= top or hit[2]):
        return hit[0], hit[1]
    speeds = [0.0]
    accels = []
    stalled = False
    u = 0.0
    while True:
        acc = float(dynamics_accel_mps2(vehicle, u * KMH_PER_MPS, throttle, grade))
        accels.append(acc)
        if u >= top:
            break
        if not acc > 1e-12 or len(speeds) > max_steps:
            stalled = True
            break
        u = u + acc * dt
        speeds.append(u)
    if len(_ORBIT_CACHE) >= _ORBIT_CACHE_MAX:
        _ORBIT_CACHE.clear()
    entry = (np.array(speeds), np.array(accels), stalled)
    for arr in entry[:2]:
        arr.setflags(write=False)
    _ORBIT_CACHE[key] = entry
    return entry[0], entry[1]


@dataclass(frozen=True)
class _Orbit:
    """A reference Euler orbit with its fuel: node speed u (m/s), acceleration a (m/s^2),
    fuel rate (L/s), cumulative distance S (m) and fuel F (L) at each node."""

    u: np.ndarray
    a: np.ndarray
    rate: np.ndarray
    S: np.ndarray
    F: np.ndarray


def _orbit(ctx: _Ctx, throttle: float, top: float) -> _Orbit:
    key = ("fuel", id(ctx.fuel_model), float(throttle))
    u, a = _kinematic_orbit(ctx.vehicle, ctx.grade, ctx.dt, throttle, top, ctx.settings.max_steps)
    hit = ctx.orbits.get(key)
    if hit is not None and hit.u.size == u.size:
        return hit
    dt = ctx.dt
    rate = np.broadcast_to(_rate_lps(ctx, u * KMH_PER_MPS, a), u.shape)
    step_s = u[:-1] * dt + 0.5 * a[:-1] * dt * dt
    S = np.concatenate(([0.0], np.cumsum(step_s)))
    F = np.concatenate(([0.0], np.cumsum(rate[:-1] * dt)))
    orbit = _Orbit(u, a, np.array(rate), S, F)
    ctx.orbits[key] = orbit
    return orbit


def _accelerate(ctx, t, s, v, vt, thr, tl, sl, rec):
    """Dynamics-model acceleration at throttle ``thr`` from v to vt, limited by tl and sl.

    Every trajectory with throttle f follows the reference orbit of f (:func:`_orbit`): an
    Euler step from v with ``a(v)`` of the length that lands on the next orbit node (or, if
    that is longer than ``dt``, a ``dt`` step and a second one that lands), then the orbit's
    ``dt`` steps, then a last step cut where vt, sl or tl is reached. Time, distance and fuel
    of the whole phase are differences of the orbit's cumulative sums.
    """
    n = v.size
    out = [np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.ones(n, dtype=bool)]
    for f in np.unique(thr):
        g = np.flatnonzero(thr == f)
        orbit = _orbit(ctx, float(f), float(np.max(vt[g])))
        res = _along_orbit(ctx, orbit, float(f), t[g], s[g], v[g], vt[g], tl[g], sl[g], rec)
        for target, part in zip(out, res, strict=True):
            target[g] = part
    return tuple(out)


def _step_rate(ctx, v, acc):
    """Fuel rate (L/s) of a step starting at v (m/s) with acceleration acc (equations 9, 8)."""
    return np.broadcast_to(_rate_lps(ctx, v * KMH_PER_MPS, acc), np.shape(v))


def _along_orbit(ctx, orb: _Orbit, throttle, t, s, v, vt, tl, sl, rec):
    """Follow ``orb`` from speeds v (see :func:`_accelerate`); returns t, s, v, fuel, ok.

    Segments: ``-2`` the first step from v (length ``h1 = min(tau1, dt)``), ``-1`` a second
    alignment step (only when ``tau1 > dt``, from ``v2 = v + a(v) dt`` up to the orbit node),
    ``j >= k1`` the orbit step from node j. Each end condition is located in a segment with
    the time ``h`` spent in it; the earliest condition ends the phase.
    """
    dt = ctx.dt
    u, a, rate, S, F = orb.u, orb.a, orb.rate, orb.S, orb.F
    last = u.size - 1
    kmh = KMH_PER_MPS
    a0 = dynamics_accel_mps2(ctx.vehicle, v * kmh, throttle, ctx.grade)
    r0 = _step_rate(ctx, v, a0)
    k1 = np.searchsorted(u, v, side="right")              # u[k1 - 1] <= v < u[k1]
    ok = (a0 > 1e-12) & (k1 <= last)
    a0 = np.where(ok, a0, 1.0)
    k1 = np.minimum(k1, last)
    u1 = u[k1]
    tau1 = (u1 - v) / a0
    two = tau1 > dt
    h1 = np.where(two, dt, tau1)
    v2 = np.where(two, v + a0 * dt, u1)
    a2 = dynamics_accel_mps2(ctx.vehicle, v2 * kmh, throttle, ctx.grade)
    ok &= ~two | (a2 > 1e-12)
    a2 = np.where(a2 > 1e-12, a2, 1.0)
    r2 = _step_rate(ctx, v2, a2)
    h2 = np.where(two, (u1 - v2) / a2, 0.0)
    ds1 = v * h1 + 0.5 * a0 * h1 * h1
    ds2 = v2 * h2 + 0.5 * a2 * h2 * h2
    c_t, c_s, c_f = h1 + h2, ds1 + ds2, r0 * h1 + r2 * h2      # totals at orbit node k1

    # speed target vt
    in0 = vt <= v + a0 * h1
    in1 = ~in0 & two & (vt <= u1)
    m = np.clip(np.searchsorted(u, vt, side="right") - 1, k1, last)
    h_vo = (vt - u[m]) / a[m]
    h_v = np.select([in0, in1], [(vt - v) / a0, (vt - v2) / a2], h_vo)
    tau_v = np.select([in0, in1], [h_v, h1 + h_v],
                      np.where(vt <= u[last], c_t + (m - k1) * dt + h_vo, np.inf))
    seg_v = np.select([in0, in1], [-2, -1], m)
    # distance limit sl
    rem = sl - s
    in0 = rem <= ds1
    in1 = ~in0 & (rem <= c_s)
    with np.errstate(invalid="ignore"):
        goal = np.where(np.isfinite(rem), S[k1] + (rem - c_s), S[last] + 1.0)
    j = np.clip(np.searchsorted(S, goal, side="right") - 1, k1, last)
    h_so = _time_to_cover(u[j], a[j], rem - c_s - (S[j] - S[k1]))
    h_s = np.select([in0, in1], [_time_to_cover(v, a0, rem), _time_to_cover(v2, a2, rem - ds1)],
                    h_so)
    tau_s = np.select([in0, in1], [h_s, h1 + h_s],
                      np.where(np.isfinite(rem) & (j < last), c_t + (j - k1) * dt + h_so,
                               np.inf))
    seg_s = np.select([in0, in1], [-2, -1], j)
    # time limit tl
    rem_t = tl - t
    in0 = rem_t <= h1
    in1 = ~in0 & (rem_t <= c_t)
    with np.errstate(invalid="ignore"):
        jt = k1 + np.floor(np.where(np.isfinite(rem_t), rem_t - c_t, 0.0) / dt).astype(np.int64)
    jt = np.clip(jt, k1, last)
    h_to = np.clip(rem_t - c_t - (jt - k1) * dt, 0.0, dt)
    h_t = np.select([in0, in1], [rem_t, rem_t - h1], h_to)
    seg_t = np.select([in0, in1], [-2, -1], jt)

    tau = np.minimum(np.minimum(tau_v, tau_s), rem_t)
    by_v, by_s = tau == tau_v, tau == tau_s
    by_t = (tau == rem_t) & ~by_v & ~by_s
    ok &= np.isfinite(tau)
    seg = np.where(by_v, seg_v, np.where(by_s, seg_s, seg_t))
    h = np.where(ok, np.where(by_v, h_v, np.where(by_s, h_s, h_t)), 0.0)
    sc = np.maximum(seg, k1)
    orbit_seg = seg >= 0
    first, second = seg == -2, seg == -1
    base_v = np.select([first, second], [v, v2], u[sc])
    base_a = np.select([first, second], [a0, a2], a[sc])
    base_r = np.select([first, second], [r0, r2], rate[sc])
    off_t = np.select([first, second], [0.0, h1], c_t + (sc - k1) * dt)
    off_s = np.select([first, second], [0.0, ds1], c_s + S[sc] - S[k1])
    off_f = np.select([first, second], [0.0, r0 * h1], c_f + F[sc] - F[k1])
    v_end = np.where(by_v, vt, base_v + base_a * h)
    s_end = np.where(by_s, sl, s + off_s + base_v * h + 0.5 * base_a * h * h)
    t_end = np.where(by_t, tl, t + off_t + h)
    fuel = off_f + base_r * h
    if rec is not None and ok[0]:
        pre = [(t[0], s[0], v[0], a0[0], r0[0], h1[0])]
        if two[0]:
            pre.append((t[0] + h1[0], s[0] + ds1[0], v2[0], a2[0], r2[0], h2[0]))
        n_pre = {-2: 1, -1: 2}.get(int(seg[0]), len(pre))
        for i, (tt, ss, vv, aa, rr, hh) in enumerate(pre[:n_pre]):
            if (h[0] if i == n_pre - 1 and not orbit_seg[0] else hh) > 0.0:
                rec.add(tt, ss, vv, aa, rr)
        if orbit_seg[0]:
            nodes = np.arange(k1[0], seg[0] + (1 if h[0] > 0.0 else 0))
            if nodes.size:
                rec.add(t[0] + c_t[0] + (nodes - k1[0]) * dt,
                        s[0] + c_s[0] + S[nodes] - S[k1[0]], u[nodes], a[nodes], rate[nodes])
    keep = ok
    return (np.where(keep, t_end, t), np.where(keep, s_end, s), np.where(keep, v_end, v),
            np.where(keep, fuel, 0.0), ok)


def _cruise(ctx: _Ctx, st: _State, t_limit=np.inf, s_limit=np.inf,
            rec: _Recorder | None = None) -> _State:
    """Hold the current speed until ``t_limit`` or ``s_limit`` (whichever first)."""
    n = st.v.size
    tl, sl = _as_batch(n, t_limit, s_limit)
    v = st.v
    h_t = tl - st.t
    with np.errstate(divide="ignore", invalid="ignore"):
        h_s = np.where(v > 0.0, (sl - st.s) / np.where(v > 0.0, v, 1.0),
                       np.where(sl > st.s, np.inf, 0.0))
    h_end = np.minimum(h_t, h_s)
    stuck = st.ok & ~np.isfinite(h_end)
    ok = st.ok & ~stuck
    h = np.where(ok, np.maximum(h_end, 0.0), 0.0)
    rate = _rate_lps(ctx, v * KMH_PER_MPS, 0.0)
    if rec is not None and h[0] > 0.0:
        k = np.arange(max(1, int(np.ceil(h[0] / ctx.dt - 1e-9))))
        rec.add(st.t[0] + k * ctx.dt, st.s[0] + v[0] * k * ctx.dt, np.full(k.size, v[0]),
                np.zeros(k.size), np.full(k.size, float(np.asarray(rate).ravel()[0])))
    moved = h > 0.0
    t = np.where(moved & (h == h_t), tl, st.t + h)
    s = np.where(moved & (h == h_s), sl, st.s + v * h)
    return _State(t, s, v.copy(), st.fuel + rate * h, st.stops.copy(), ok)


# --------------------------------------------------------------------------- plans


def _to_line(ctx, st, u_c, throttle, decel, d_up, rec=None):
    """Go to u_c (accelerate at ``throttle`` or slow at ``decel``) and hold it to the line."""
    st = _ramp(ctx, st, u_c, throttle, decel, s_limit=d_up, rec=rec)
    return _cruise(ctx, st, s_limit=d_up, rec=rec)


def _after_line(ctx, st, u_f, throttle, decel, zone_end, rec=None):
    """From the line: to u_f (dynamics model at ``throttle``), then hold u_f to the zone end."""
    st = _ramp(ctx, st, u_f, throttle, decel, s_limit=zone_end, rec=rec)
    return _cruise(ctx, st, s_limit=zone_end, rec=rec)


def _case2_before_line(ctx, st, v_c, a, t_r, rec=None):
    """Decelerate at a to v_c, then hold v_c until t_r (the closed form puts it at the line)."""
    st = _ramp(ctx, st, v_c, np.nan, a, rec=rec)
    return _cruise(ctx, st, t_limit=t_r, rec=rec)


def _base_before_green(ctx, st, u_hold, brake, brake_from, t_r, rec=None):
    """Reactive driver until green: slow to the limit, hold, brake just in time, wait."""
    st = _ramp(ctx, st, u_hold, np.nan, brake, t_limit=t_r, rec=rec)
    st = _cruise(ctx, st, t_limit=t_r, s_limit=brake_from, rec=rec)
    st = _ramp(ctx, st, 0.0, np.nan, brake, t_limit=t_r, rec=rec)
    return _cruise(ctx, st, t_limit=t_r, rec=rec)


_PASS, _CASE2, _BASE = 1, 2, 3


def _run_plans(ctx, rows, dec, sel, rec=None):
    """Run the decided plans of rows ``sel`` (indices); returns (final state, line time)."""
    kind = dec["kind"][sel]
    st = _State.start(rows.v0[sel])
    b = ctx.settings.comfort_decel_mps2
    thr = dec["throttle"][sel]
    d_up = rows.d_up[sel]
    zone_end = rows.zone_end[sel]
    u_f = rows.u_f / KMH_PER_MPS
    is_pass, is_case2, is_base = kind == _PASS, kind == _CASE2, kind == _BASE
    parts = []
    for mask, runner in ((is_pass, "pass"), (is_case2, "case2"), (is_base, "base")):
        if not mask.any():
            continue
        local = np.flatnonzero(mask)
        g = sel[local]
        s0 = st.take(local)
        if runner == "pass":
            s1 = _to_line(ctx, s0, dec["cruise_mps"][g], thr[local], b, d_up[local], rec)
        elif runner == "case2":
            s1 = _case2_before_line(ctx, s0, dec["cruise_mps"][g], dec["decel"][g],
                                    dec["t_eff"][g], rec)
        else:
            s1 = _base_before_green(ctx, s0, dec["cruise_mps"][g], dec["decel_brake"][g],
                                    dec["brake_from"][g], dec["t_eff"][g], rec)
            s1 = _to_line(ctx, s1, u_f, thr[local], b, d_up[local], rec)
        line_t = s1.t.copy()
        s2 = _after_line(ctx, s1, u_f, thr[local], b, zone_end[local], rec)
        parts.append((local, s2, line_t))
    n = sel.size
    out = _State(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.int64),
                 np.zeros(n, bool))
    line = np.full(n, np.nan)
    for local, s2, line_t in parts:
        out.t[local], out.s[local], out.v[local] = s2.t, s2.s, s2.v
        out.fuel[local], out.stops[local], out.ok[local] = s2.fuel, s2.stops, s2.ok
        line[local] = line_t
    return out, line


# --------------------------------------------------------------------------- rows


@dataclass(frozen=True)
class _Rows:
    speed_kmh: np.ndarray
    t_r: np.ndarray
    d_up: np.ndarray
    d_down: np.ndarray
    t_g: np.ndarray
    t_red: np.ndarray
    u_f: float
    reason: np.ndarray

    @property
    def n(self) -> int:
        return self.speed_kmh.size

    @property
    def v0(self) -> np.ndarray:
        return self.speed_kmh / KMH_PER_MPS

    @property
    def zone_end(self) -> np.ndarray:
        return self.d_up + self.d_down

    @property
    def valid(self) -> np.ndarray:
        return self.reason == ""


def _optional(values, n, default):
    if values is None:
        return np.full(n, default)
    arr = np.broadcast_to(np.asarray(values, dtype=float), (n,)).copy()
    return np.where(np.isnan(arr), default, arr)


def _prepare_rows(ctx, initial_speed_kmh, time_to_green_s, d_up_m, d_down_m,
                  green_remaining_s, red_duration_s, speed_limit_kmh) -> _Rows:
    u_f = float(speed_limit_kmh)
    if not (np.isfinite(u_f) and u_f > 0.0):
        raise ValueError(f"speed_limit_kmh must be a positive number, got {speed_limit_kmh!r}")
    try:
        speed, t_r, d_up = (np.array(x, dtype=float) for x in np.broadcast_arrays(
            np.asarray(initial_speed_kmh, dtype=float), np.asarray(time_to_green_s, dtype=float),
            np.asarray(d_up_m, dtype=float)))
    except ValueError as exc:
        raise ValueError(f"approach arrays do not broadcast: {exc}") from None
    if speed.ndim > 1:
        raise ValueError("approach inputs must be scalars or 1-D arrays")
    speed, t_r, d_up = (np.atleast_1d(x) for x in (speed, t_r, d_up))
    n = speed.size
    d_down = _optional(d_down_m, n, np.nan)
    no_default = np.zeros(n, dtype=bool)
    default_text = ""
    if np.isnan(d_down).any():
        try:
            default = default_d_down_m(ctx.vehicle, u_f, ctx.settings.d_down_throttle,
                                       ctx.grade, ctx.settings.dt_s)
        except ValueError as exc:
            # e.g. a steep upgrade: the throttle of the default zone exit cannot reach the
            # limit; the rows without a d_down_m of their own say so (the others still run)
            no_default = np.isnan(d_down)
            default_text = f"no default d_down_m ({exc}): give d_down_m"
        else:
            d_down = np.where(np.isnan(d_down), default, d_down)
    t_g = _optional(green_remaining_s, n, np.inf)
    t_red = _optional(red_duration_s, n, np.nan)
    reason = np.full(n, "", dtype=object)
    checks = (
        (~np.isfinite(speed), "initial_speed_kmh is missing or not finite"),
        (speed < 0.0, "initial_speed_kmh is negative"),
        (~np.isfinite(t_r), "time_to_green_s is missing or not finite"),
        (t_r < 0.0, "time_to_green_s is negative"),
        (~np.isfinite(d_up), "d_up_m is missing or not finite"),
        (d_up <= 0.0, "d_up_m must be > 0 (the bus must be upstream of the stop line)"),
        (no_default, default_text),
        (~no_default & (~np.isfinite(d_down) | (d_down < 0.0)),
         "d_down_m must be a finite number >= 0"),
        (t_g < 0.0, "green_remaining_s is negative"),
        (t_red < 0.0, "red_duration_s is negative"),
    )
    for bad, text in checks[::-1]:
        reason = np.where(bad, text, reason)
    return _Rows(speed, t_r, d_up, d_down, t_g, t_red, u_f, reason)


# --------------------------------------------------------------------------- decisions


def _empty_decisions(n):
    nan = np.full(n, np.nan)
    return {"kind": np.zeros(n, dtype=np.int64), "case": np.full(n, "infeasible", dtype=object),
            "throttle": nan.copy(), "decel": nan.copy(), "decel_report": nan.copy(),
            "cruise_mps": nan.copy(), "t_eff": nan.copy(), "decel_brake": nan.copy(),
            "brake_from": nan.copy(), "fuel_l": nan.copy(), "time_s": nan.copy(),
            "stops": np.zeros(n, dtype=np.int64), "line_s": nan.copy()}


def _green_throttle(ctx, strategy):
    s = ctx.settings
    return s.case1_throttle if strategy == "eco_cacc" else s.typical_throttle


def _resolve_signal(ctx, rows, strategy, reason):
    """Effective time to green per row and which rows pass on the current green."""
    t_eff = rows.t_r.copy()
    valid = reason == ""
    green_now = valid & (rows.t_r == 0.0)
    passes = green_now & ~np.isfinite(rows.t_g)
    check = np.flatnonzero(green_now & np.isfinite(rows.t_g))
    if check.size:
        b = ctx.settings.comfort_decel_mps2
        st = _to_line(ctx, _State.start(rows.v0[check]), rows.u_f / KMH_PER_MPS,
                      _green_throttle(ctx, strategy), b, rows.d_up[check])
        made_it = st.ok & (st.t <= rows.t_g[check] + _TIME_TOL_S)
        passes[check] = made_it
        missed = check[~made_it]
        t_eff[missed] = rows.t_g[missed] + rows.t_red[missed]
        reason = reason.copy()
        reason[missed[~np.isfinite(t_eff[missed])]] = (
            "cannot reach the stop line before the green ends and red_duration_s is not given")
    return t_eff, passes, reason


def _decide(ctx, rows, strategy, grid):
    """Decide the plan of every row; eco case 2 is evaluated here too (grid search)."""
    n = rows.n
    s = ctx.settings
    b = s.comfort_decel_mps2
    u_f = rows.u_f / KMH_PER_MPS
    dec = _empty_decisions(n)
    reason = rows.reason.copy()
    t_eff, passes, reason = _resolve_signal(ctx, rows, strategy, reason)
    valid = reason == ""
    v0, d_up = rows.v0, rows.d_up
    hold = hold_arrival_time_s(rows.speed_kmh, d_up, rows.u_f, b)
    red = valid & ~passes
    case1 = red & (hold >= t_eff - _TIME_TOL_S)
    case2 = red & ~case1
    dec["t_eff"] = np.where(valid, t_eff, np.nan)
    dec["case"] = np.where(passes, "green_pass", np.where(case1, "1", np.where(case2, "2",
                                                                               "infeasible")))
    with np.errstate(divide="ignore", invalid="ignore"):
        u_c = np.where(passes, u_f, np.minimum(d_up / t_eff, u_f))
    slows = v0 > u_c
    if strategy in ("eco_cacc", "glosa"):
        pass_rows = passes | case1
        dec["kind"] = np.where(pass_rows, _PASS, dec["kind"])
        dec["cruise_mps"] = np.where(pass_rows, u_c, dec["cruise_mps"])
        dec["throttle"] = np.where(pass_rows, _green_throttle(ctx, strategy), dec["throttle"])
        dec["decel_report"] = np.where(pass_rows & slows, b, np.nan)
    if strategy == "glosa":
        a_lo = case2_min_decel_mps2(rows.speed_kmh, t_eff, d_up)
        a_g = np.where(case2, np.maximum(b, a_lo * (1.0 + _BOUNDARY_MARGIN)), np.nan)
        w, ok = _case2_decel_mps(v0, t_eff, d_up, a_g)
        ok = ok & (v0 - w <= u_f * (1.0 + 1e-12)) & (a_g <= s.max_decel_mps2)
        good = case2 & ok
        reason = np.where(case2 & ~ok, _too_hard_reason(a_lo, s.max_decel_mps2), reason)
        dec["kind"] = np.where(good, _CASE2, dec["kind"])
        dec["cruise_mps"] = np.where(good, v0 - w, dec["cruise_mps"])
        dec["decel"] = np.where(good, a_g, np.nan)
        dec["decel_report"] = np.where(good, a_g, dec["decel_report"])
        dec["throttle"] = np.where(good, s.typical_throttle, dec["throttle"])
    elif strategy == "base":
        reason = _decide_base(ctx, rows, dec, valid, passes, t_eff, hold, reason)
    elif strategy == "eco_cacc":
        reason = _eco_grid_search(ctx, rows, dec, np.flatnonzero(case2), t_eff, grid, reason)
    else:
        raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")
    dec["reason"] = reason
    return dec


def _too_hard_reason(a_needed, a_max):
    text = np.array([f"must decelerate at >= {x:.2f} m/s^2 (limit {a_max:g}) to avoid "
                     "reaching the stop line on red" for x in np.atleast_1d(a_needed)],
                    dtype=object)
    return text


def _decide_base(ctx, rows, dec, valid, passes, t_eff, hold, reason):
    s = ctx.settings
    b = s.comfort_decel_mps2
    v0, d_up = rows.v0, rows.d_up
    u_f = rows.u_f / KMH_PER_MPS
    red = valid & ~passes & (t_eff > 0.0)
    u_hold = np.minimum(v0, u_f)
    with np.errstate(divide="ignore", invalid="ignore"):
        needed = v0 * v0 / (2.0 * d_up)
    brake = np.maximum(b, needed)
    cannot_stop = red & (brake > s.max_decel_mps2)
    harmless = cannot_stop & (hold >= t_eff - _TIME_TOL_S)
    brake = np.where(harmless, b, brake)
    with np.errstate(invalid="ignore"):
        brake_from = np.where(harmless, np.inf, d_up - u_hold * u_hold / (2.0 * brake))
    bad = cannot_stop & ~harmless
    text = np.array([f"cannot stop before the stop line (needs {x:.2f} m/s^2 > "
                     f"{s.max_decel_mps2:g})" for x in np.atleast_1d(needed)], dtype=object)
    reason = np.where(bad, text, reason)
    good = (reason == "") & valid
    t_base = np.where(passes, 0.0, t_eff)
    dec["kind"] = np.where(good, _BASE, 0)
    dec["t_eff"] = np.where(good, t_base, dec["t_eff"])
    dec["cruise_mps"] = np.where(good, u_hold, np.nan)
    dec["decel_brake"] = np.where(good, brake, np.nan)
    dec["brake_from"] = np.where(good, np.where(passes, np.inf, brake_from), np.nan)
    dec["throttle"] = np.where(good, s.typical_throttle, np.nan)
    return reason


def _case2_candidates(ctx, rows, rows_c, t_r, decels, f_grid):
    """Simulate case 2 for rows ``rows_c`` and every (decels[i, j], f_grid[k]).

    ``decels`` is (m, A) with NaN where there is no candidate. The feasible (row, a) pairs
    are simulated up to the stop line (constant deceleration on a flat (pair x step) layout,
    then cruise); each pair's state is repeated for every f_p and the post-line phases run for
    all (row x a x f_p) candidates at once. Returns (m, A, F) arrays fuel_l (inf where
    infeasible), time_s and stops, and (m, A) arrays cruise_mps and line_s.
    """
    m, n_a = decels.shape
    n_f = f_grid.size
    u_f = rows.u_f / KMH_PER_MPS
    v0, d_up = rows.v0[rows_c], rows.d_up[rows_c]
    with np.errstate(invalid="ignore"):
        w, ok = _case2_decel_mps(v0[:, None], t_r[:, None], d_up[:, None], decels)
        ok &= (v0[:, None] - w <= u_f * (1.0 + 1e-12))
    fuel = np.full((m, n_a, n_f), np.inf)
    time_s = np.full((m, n_a, n_f), np.nan)
    stops = np.zeros((m, n_a, n_f), dtype=np.int64)
    cruise = np.full((m, n_a), np.nan)
    line = np.full((m, n_a), np.nan)
    r_i, a_i = np.nonzero(ok)
    if r_i.size == 0:
        return fuel, time_s, stops, cruise, line
    pre = _case2_before_line(ctx, _State.start(v0[r_i]), v0[r_i] - w[r_i, a_i],
                             decels[r_i, a_i], t_r[r_i])
    cruise[r_i, a_i] = pre.v
    line[r_i, a_i] = pre.t
    rep = np.repeat(np.arange(r_i.size), n_f)
    f_i = np.tile(np.arange(n_f), r_i.size)
    post = _after_line(ctx, pre.take(rep), u_f, f_grid[f_i], ctx.settings.comfort_decel_mps2,
                       rows.zone_end[rows_c][r_i][rep])
    where = (r_i[rep], a_i[rep], f_i)
    fuel[where] = np.where(post.ok & _exits_at_limit(post.v, u_f), post.fuel, np.inf)
    time_s[where] = post.t
    stops[where] = post.stops
    return fuel, time_s, stops, cruise, line


def _exits_at_limit(v_exit, u_f):
    """True where the zone is left at the speed limit (the plans end cruising at u_f)."""
    return v_exit >= u_f * (1.0 - 1e-12)


def _refined_decels(decels, fuel, best_a, n_points):
    """Evenly spaced decelerations strictly between the best a's evaluated neighbours."""
    m = decels.shape[0]
    feasible_a = np.where(np.isfinite(fuel).any(axis=2), decels, np.nan)
    best = decels[np.arange(m), best_a][:, None]
    with np.errstate(invalid="ignore"):
        below = np.where(feasible_a < best, feasible_a, -np.inf).max(axis=1)
        above = np.where(decels > best, decels, np.inf).min(axis=1)
    lo = np.where(np.isfinite(below), below, best[:, 0])
    hi = np.where(np.isfinite(above), above, best[:, 0])
    frac = np.arange(1, n_points + 1) / (n_points + 1)
    new = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    return np.where((hi > lo)[:, None], new, np.nan)


def _eco_grid_search(ctx, rows, dec, idx, t_eff, grid, reason):
    """Enumerate the (a, f_p) grid for the case-2 rows ``idx``, refine a, keep the least fuel.

    Candidates: every grid a (plus the boundary ``a_lo (1 + 1e-9)`` if
    ``grid.include_boundary``) with every grid f_p. Then ``grid.refine_rounds`` times:
    ``grid.refine_points`` evenly spaced decelerations strictly between the best a and its
    evaluated neighbours, again with every f_p. Ties keep the earliest candidate.
    """
    reason = reason.copy()
    if idx.size == 0:
        return reason
    s = ctx.settings
    a_grid = np.asarray(grid.decel_mps2)
    a_grid = a_grid[a_grid <= s.max_decel_mps2 + 1e-12]
    f_grid = np.asarray(grid.throttle)
    n_f = f_grid.size
    per_chunk = max(1, s.chunk_candidates // ((a_grid.size + 1) * n_f))
    for start in range(0, idx.size, per_chunk):
        rows_c = idx[start:start + per_chunk]
        m = rows_c.size
        t_r = t_eff[rows_c]
        a_lo = case2_min_decel_mps2(rows.speed_kmh[rows_c], t_r, rows.d_up[rows_c])
        decels = np.broadcast_to(a_grid, (m, a_grid.size))
        if grid.include_boundary:
            edge = a_lo * (1.0 + _BOUNDARY_MARGIN)
            edge = np.where((edge > 0.0) & (edge <= s.max_decel_mps2), edge, np.nan)
            decels = np.column_stack([decels, edge])
        fuel, time_s, stops, cruise, line = _case2_candidates(ctx, rows, rows_c, t_r, decels,
                                                              f_grid)
        for _ in range(grid.refine_rounds + 1):
            flat = fuel.reshape(m, -1)
            best = np.argmin(flat, axis=1)
            if decels.shape[1] == 0 or _ == grid.refine_rounds:
                break
            extra = _refined_decels(decels, fuel, best // n_f, grid.refine_points)
            more = _case2_candidates(ctx, rows, rows_c, t_r, extra, f_grid)
            decels = np.column_stack([decels, extra])
            fuel, time_s, stops = (np.concatenate([x, y], axis=1) for x, y in
                                   zip((fuel, time_s, stops), more[:3], strict=True))
            cruise, line = (np.column_stack([x, y]) for x, y in
                            zip((cruise, line), more[3:], strict=True))
        r = np.arange(m)
        b_a, b_f = best // n_f, best % n_f
        found = np.isfinite(fuel[r, b_a, b_f])
        g, fr, fa, ff = rows_c[found], r[found], b_a[found], b_f[found]
        dec["kind"][g] = _CASE2
        dec["decel"][g] = decels[fr, fa]
        dec["decel_report"][g] = decels[fr, fa]
        dec["throttle"][g] = f_grid[ff]
        dec["cruise_mps"][g] = cruise[fr, fa]
        dec["fuel_l"][g] = fuel[fr, fa, ff]
        dec["time_s"][g] = time_s[fr, fa, ff]
        dec["stops"][g] = stops[fr, fa, ff]
        dec["line_s"][g] = line[fr, fa]
        if (~found).any():
            where = rows_c[~found]
            hard = a_lo[~found] > a_grid.max()
            reason[where[hard]] = _too_hard_reason(a_lo[~found][hard], s.max_decel_mps2)
            reason[where[~hard]] = ("no feasible (a, f_p) candidate: none reaches the speed "
                                    "limit by the end of the zone")
    return reason


def _evaluate(ctx, rows, strategy, grid):
    """Decide and simulate every row; returns the decision dict with results filled in."""
    dec = _decide(ctx, rows, strategy, grid)
    reason = dec["reason"]
    todo = np.flatnonzero((reason == "") & (dec["kind"] > 0) & np.isnan(dec["fuel_l"]))
    if todo.size:
        st, line = _run_plans(ctx, rows, dec, todo)
        dec["fuel_l"][todo] = st.fuel
        dec["time_s"][todo] = st.t
        dec["stops"][todo] = st.stops
        dec["line_s"][todo] = line
        failed = todo[~st.ok]
        reason[failed] = "the dynamics model cannot reach the target speed at this throttle"
        slow = todo[st.ok & ~_exits_at_limit(st.v, rows.u_f / KMH_PER_MPS)]
        reason[slow] = (f"does not reach the speed limit ({rows.u_f:g} km/h) by the end of the "
                        "zone: d_down too short or grade too steep for the throttle")
    early = (reason == "") & (dec["line_s"] < np.nan_to_num(dec["t_eff"]) - _LINE_GUARD_S) \
        & (dec["case"] != "green_pass")
    reason[early] = "internal: plan would reach the stop line on red"
    feasible = (reason == "") & (dec["kind"] > 0)
    reason[~feasible & (reason == "")] = "no plan"
    dec["feasible"] = feasible
    dec["case"] = np.where(feasible, dec["case"], "infeasible")
    return dec


# --------------------------------------------------------------------------- public API


def default_d_down_m(vehicle: Vehicle, speed_limit_kmh: float,
                     throttle: float = DEFAULT_SETTINGS.d_down_throttle, grade: float = 0.0,
                     dt_s: float = DEFAULT_SETTINGS.dt_s) -> float:
    """Distance to accelerate from 0 to u_f at ``throttle`` with the dynamics model, m.

    Same Euler stepping as the profiles (equation 1, step ``dt_s``, exact last step).

    Raises
    ------
    ValueError
        If the throttle cannot reach ``speed_limit_kmh`` (F <= R below it).
    """
    if not (np.isfinite(speed_limit_kmh) and speed_limit_kmh > 0.0):
        raise ValueError("speed_limit_kmh must be > 0")
    if not 0.0 < throttle <= 1.0:
        raise ValueError("throttle must be in (0, 1]")
    settings = AdvisorSettings(dt_s=dt_s, d_down_throttle=throttle)
    ctx = _Ctx(vehicle, QuadraticFuelModel(0.0, 0.0, 0.0), float(grade), settings)
    st = _ramp(ctx, _State.start(0.0), speed_limit_kmh / KMH_PER_MPS, throttle, 1.0)
    if not st.ok[0]:
        raise ValueError(f"throttle {throttle} cannot reach {speed_limit_kmh} km/h "
                         "with this vehicle and grade")
    return float(st.s[0])


def _context(vehicle, fuel_model, grade, settings) -> _Ctx:
    if not isinstance(vehicle, Vehicle):
        raise ValueError("vehicle must be a pipeline.physics.Vehicle")
    if not callable(getattr(fuel_model, "fuel_rate_lps", None)):
        raise ValueError("fuel_model must provide fuel_rate_lps(power_kw), "
                         "e.g. a QuadraticFuelModel")
    if not isinstance(settings, AdvisorSettings):
        raise ValueError("settings must be an AdvisorSettings")
    if not np.isfinite(grade):
        raise ValueError("grade must be finite")
    return _Ctx(vehicle, fuel_model, float(grade), settings)


def _check_strategy(strategy):
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")


def _frame(rows, dec, strategy, with_signal):
    feasible = dec["feasible"]
    frame = pd.DataFrame({
        "initial_speed_kmh": rows.speed_kmh,
        "time_to_green_s": rows.t_r,
        "d_up_m": rows.d_up,
        "d_down_m": rows.d_down,
        "strategy": strategy,
        "case": dec["case"].astype(str),
        "decel_mps2": np.where(feasible, dec["decel_report"], np.nan),
        "throttle": np.where(feasible, dec["throttle"], np.nan),
        "fuel_ml": np.where(feasible, 1000.0 * dec["fuel_l"], np.nan),
        "travel_time_s": np.where(feasible, dec["time_s"], np.nan),
        "stops": np.where(feasible, dec["stops"], 0).astype(np.int64),
        "feasible": feasible.astype(bool),
        "reason": dec["reason"].astype(str),
    }, columns=list(EVAL_COLUMNS))
    if with_signal:
        frame["green_remaining_s"] = rows.t_g
        frame["red_duration_s"] = rows.t_red
    return frame


def optimise_approaches(vehicle: Vehicle, fuel_model, initial_speed_kmh, time_to_green_s, d_up_m,
                        d_down_m=None, speed_limit_kmh: float = 65.0,
                        grid: CandidateGrid = DEFAULT_GRID, *, strategy: str = "eco_cacc",
                        green_remaining_s=None, red_duration_s=None, grade: float = 0.0,
                        settings: AdvisorSettings = DEFAULT_SETTINGS,
                        fuel_basis: bool = False) -> pd.DataFrame:
    """Evaluate a strategy on many approaches at once (vectorised over approaches and grid).

    For Eco-CACC every case-2 approach is simulated for every feasible (a, f_p) of ``grid``,
    ``settings.chunk_candidates`` trajectories at a time, and the least fuel is kept.

    Parameters
    ----------
    vehicle : Vehicle
        Bus parameters.
    fuel_model : QuadraticFuelModel
        Any object with ``fuel_rate_lps(power_kw)`` (equation 8).
    initial_speed_kmh, time_to_green_s, d_up_m : float or 1-D array
        Approaches (broadcast together).
    d_down_m : float, 1-D array or None
        None (or NaN entries): :func:`default_d_down_m` for ``speed_limit_kmh``.
    speed_limit_kmh : float
        u_f, km/h (one value for all approaches).
    grid : CandidateGrid
        The (a, f_p) candidates of case 2 (Eco-CACC only).
    strategy : str
        'eco_cacc', 'base' or 'glosa'.
    green_remaining_s, red_duration_s : float, 1-D array or None
        Initial-green inputs, used where ``time_to_green_s == 0``.
    grade : float
        Constant grade, rise/run.
    settings : AdvisorSettings
        Fixed parameters.
    fuel_basis : bool
        Add :data:`FUEL_BASIS_COLUMNS` and :data:`REST_COLUMN`: each decided plan's fuel per
        unit coefficient and its time at rest (:func:`plan_fuel_basis_ml`).

    Returns
    -------
    pandas.DataFrame
        One row per approach, columns :data:`EVAL_COLUMNS` (plus ``green_remaining_s`` and
        ``red_duration_s`` when given, and the fuel basis when asked). ``fuel_ml``,
        ``travel_time_s``, ``decel_mps2`` and ``throttle`` are NaN for infeasible rows.

    Raises
    ------
    ValueError
        Invalid parameters (vehicle, model, limit, grid, strategy, unbroadcastable arrays).
    """
    _check_strategy(strategy)
    if not isinstance(grid, CandidateGrid):
        raise ValueError("grid must be a CandidateGrid")
    ctx = _context(vehicle, fuel_model, grade, settings)
    rows = _prepare_rows(ctx, initial_speed_kmh, time_to_green_s, d_up_m, d_down_m,
                         green_remaining_s, red_duration_s, speed_limit_kmh)
    dec = _evaluate(ctx, rows, strategy, grid)
    frame = _frame(rows, dec, strategy,
                   with_signal=green_remaining_s is not None or red_duration_s is not None)
    if fuel_basis:
        frame = frame.assign(**plan_fuel_basis_ml(ctx, rows, dec))
    return frame


FUEL_BASIS_COLUMNS = ("fuel_ml_per_a0", "fuel_ml_per_a1", "fuel_ml_per_a2")
"""A feasible plan's fuel per unit of each coefficient: the plan's fuel under any model
(a0, a1, a2) is a0 * fuel_ml_per_a0 + a1 * fuel_ml_per_a1 + a2 * fuel_ml_per_a2."""
REST_COLUMN = "rest_s"
"""A feasible plan's time at rest: its steps starting below :data:`REST_SPEED_KMH`, which
equation 8 charges (nearly) a0 (part of fuel_ml_per_a0 / 1000)."""
REST_SPEED_KMH = 1e-3
"""A step starting below this speed (0.28 mm/s) is at rest. A plan that waits for green at
the line holds a closed-form cruise speed that comes out at 1e-8 km/h rather than exactly
0; a bus in motion, sampled every 0.1 s, starts no step this slowly but its very last
braking one."""


@dataclass(frozen=True)
class _AtRest:
    """A 'fuel model' of 1 L/s at rest and 0 elsewhere, rated by speed: its fuel is the
    time at rest."""

    def rate_by_speed_lps(self, speed_kmh):
        return (np.asarray(speed_kmh, dtype=float) < REST_SPEED_KMH).astype(float)

    def fuel_rate_lps(self, power_kw):
        raise NotImplementedError("_AtRest is rated by speed (rate_by_speed_lps)")


@dataclass(frozen=True)
class RestRateFuelModel:
    """Equation 8 in motion, another rate at rest: ``model``'s fuel rate for every step
    but those starting below :data:`REST_SPEED_KMH`, which burn ``rest_lps``.

    Equation 8 charges a0 at rest, as for any P <= 0. A bus's measured idle rate may be
    lower (a least-squares a0 also carries the low-power samples in motion; a hybrid's
    engine may stop at rest), and an optimiser that knows it prices waiting at the line
    accordingly: Eco-CACC's case 2 may then choose another deceleration and throttle.

    Parameters
    ----------
    model : QuadraticFuelModel
        Any object with ``fuel_rate_lps(power_kw)``, L/s (equation 8).
    rest_lps : float
        Fuel rate at rest, L/s (finite, >= 0; 0 for an engine that stops).
    """

    model: object
    rest_lps: float

    def __post_init__(self) -> None:
        if not callable(getattr(self.model, "fuel_rate_lps", None)):
            raise ValueError("model must provide fuel_rate_lps(power_kw)")
        rate = self.rest_lps
        if not (isinstance(rate, numbers.Real) and not isinstance(rate, bool)
                and np.isfinite(rate) and rate >= 0):
            raise ValueError(f"rest_lps must be a finite rate >= 0 L/s (got {rate!r})")
        object.__setattr__(self, "rest_lps", float(rate))

    def fuel_rate_lps(self, power_kw):
        """The model's rate in motion, L/s (the rate at rest needs the speed: the advisor
        applies it)."""
        return self.model.fuel_rate_lps(power_kw)


def plan_fuel_basis_ml(ctx: _Ctx, rows: _Rows, dec: dict) -> dict[str, np.ndarray]:
    """The decided plans rerun under the unit models (1, 0, 0), (0, 1, 0), (0, 0, 1), and
    under :class:`_AtRest` for their time at rest.

    Equation (8) is linear in (a0, a1, a2) for a given trajectory, and a plan's trajectory
    (the dynamics model at its decided decelerations, cruise speeds and throttles) does not
    depend on the fuel model. So each plan's fuel is a0 T + a1 sum(P+ dt) + a2 sum(P+^2 dt),
    and these three sums (in mL per unit coefficient: s, kW s, kW^2 s times 1000) give its
    fuel under any other model without optimising again. The time at rest (s) prices the
    plan with another rate at rest than a0 (a measured idle rate, an engine that stops).

    Parameters
    ----------
    ctx : _Ctx
        The context the plans were decided in (vehicle, grade, settings; its fuel model is
        not used).
    rows : _Rows
        The approaches.
    dec : dict
        Their decisions (:func:`_evaluate`), ``feasible`` among them.

    Returns
    -------
    dict of str to numpy.ndarray
        :data:`FUEL_BASIS_COLUMNS` -> per row, mL per unit a0 (L/s), a1 (L/(s kW)) and a2
        (L/(s kW^2)); :data:`REST_COLUMN` -> time at rest, s; NaN for infeasible rows.
    """
    from pipeline.fuel_model import QuadraticFuelModel

    feasible = np.flatnonzero(dec["feasible"])
    out = {}
    units = [QuadraticFuelModel(*u) for u in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
    for name, unit, scale in zip((*FUEL_BASIS_COLUMNS, REST_COLUMN), (*units, _AtRest()),
                                 (1000.0, 1000.0, 1000.0, 1.0), strict=True):
        values = np.full(len(dec["feasible"]), np.nan)
        if feasible.size:
            unit_ctx = _context(ctx.vehicle, unit, ctx.grade, ctx.settings)
            values[feasible] = scale * _run_plans(unit_ctx, rows, dec, feasible)[0].fuel
        out[name] = values
    return out


def evaluate_approach(vehicle: Vehicle, fuel_model, approach: Approach, strategy: str = "eco_cacc",
                      grid: CandidateGrid = DEFAULT_GRID,
                      settings: AdvisorSettings = DEFAULT_SETTINGS) -> ApproachResult:
    """Evaluate one strategy on one approach and return its profile.

    The plan is decided exactly as in :func:`optimise_approaches` and then re-simulated
    with recording; ``fuel_ml`` is the integral of the returned profile.

    Parameters
    ----------
    vehicle, fuel_model, grid, settings
        As in :func:`optimise_approaches`.
    approach : Approach
        The approach.
    strategy : str
        'eco_cacc', 'base' or 'glosa'.
    """
    _check_strategy(strategy)
    if not isinstance(approach, Approach):
        raise ValueError("approach must be an Approach")
    if not isinstance(grid, CandidateGrid):
        raise ValueError("grid must be a CandidateGrid")
    ctx = _context(vehicle, fuel_model, approach.grade, settings)
    rows = _prepare_rows(ctx, approach.initial_speed_kmh, approach.time_to_green_s,
                         approach.d_up_m, approach.d_down_m, approach.green_remaining_s,
                         approach.red_duration_s, approach.speed_limit_kmh)
    dec = _evaluate(ctx, rows, strategy, grid)
    if not dec["feasible"][0]:
        return ApproachResult(feasible=False, reason=str(dec["reason"][0]), strategy=strategy,
                              case="infeasible", d_down_m=float(rows.d_down[0]))
    rec = _Recorder()
    st, line = _run_plans(ctx, rows, dec, np.array([0]), rec)
    if not st.ok[0]:
        return ApproachResult(feasible=False, strategy=strategy, case="infeasible",
                              reason="the dynamics model cannot reach the target speed",
                              d_down_m=float(rows.d_down[0]))
    profile = rec.profile(ctx, st)
    return ApproachResult(
        feasible=True, reason="", strategy=strategy, case=str(dec["case"][0]),
        decel_mps2=float(dec["decel_report"][0]), throttle=float(dec["throttle"][0]),
        cruise_speed_kmh=float(dec["cruise_mps"][0] * KMH_PER_MPS), fuel_ml=profile.fuel_ml(),
        travel_time_s=float(profile.time_s[-1]), stops=int(st.stops[0]),
        d_down_m=float(rows.d_down[0]), time_to_green_s=float(dec["t_eff"][0]),
        stop_line_time_s=float(line[0]), profile=profile)


def optimise_approach(vehicle: Vehicle, fuel_model, approach: Approach,
                      grid: CandidateGrid = DEFAULT_GRID,
                      settings: AdvisorSettings = DEFAULT_SETTINGS) -> ApproachResult:
    """Eco-CACC advice for one approach (:func:`evaluate_approach` with 'eco_cacc')."""
    return evaluate_approach(vehicle, fuel_model, approach, "eco_cacc", grid, settings)


def evaluation_grid(vehicle: Vehicle, fuel_model, speeds_kmh=tuple(range(20, 66, 5)),
                    times_to_green_s=tuple(range(0, 46, 5)), d_up_m=(150.0, 200.0, 250.0, 300.0),
                    speed_limit_kmh: float = 65.0, d_down_m: float | None = None,
                    strategies=STRATEGIES, grid: CandidateGrid = DEFAULT_GRID,
                    grade: float = 0.0,
                    settings: AdvisorSettings = DEFAULT_SETTINGS,
                    fuel_basis: bool = False) -> pd.DataFrame:
    """All strategies on the full factorial of arrival speeds x times to green x d_up.

    Parameters
    ----------
    vehicle, fuel_model, speed_limit_kmh, grid, grade, settings, fuel_basis
        As in :func:`optimise_approaches`.
    speeds_kmh : sequence of float
        Arrival speeds, km/h (default 20, 25, ..., 65).
    times_to_green_s : sequence of float
        t_r, s (default 0, 5, ..., 45).
    d_up_m : sequence of float
        Upstream lengths, m (default 150, 200, 250, 300).
    d_down_m : float or None
        Downstream length for all (None: default).
    strategies : sequence of str
        Subset of :data:`STRATEGIES`.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`EVAL_COLUMNS`, one row per approach and strategy.
    """
    strategies = tuple(strategies)
    if not strategies:
        raise ValueError("strategies must not be empty")
    for name in strategies:
        _check_strategy(name)
    axes = [np.asarray(x, dtype=float).ravel() for x in (speeds_kmh, times_to_green_s, d_up_m)]
    if any(ax.size == 0 for ax in axes):
        raise ValueError("speeds_kmh, times_to_green_s and d_up_m must not be empty")
    mesh = [m.ravel() for m in np.meshgrid(*axes, indexing="ij")]
    frames = [optimise_approaches(vehicle, fuel_model, mesh[0], mesh[1], mesh[2], d_down_m,
                                  speed_limit_kmh, grid, strategy=name, grade=grade,
                                  settings=settings, fuel_basis=fuel_basis)
              for name in strategies]
    return pd.concat(frames, ignore_index=True)


def strategy_savings(frame: pd.DataFrame, reference: str = "eco_cacc") -> pd.DataFrame:
    """Fuel and time of ``reference`` against the other strategies, per case and overall.

    Approaches are matched on (initial_speed_kmh, time_to_green_s, d_up_m, d_down_m) and only
    those feasible for both strategies are kept. The case is the reference's.

    Returns
    -------
    pandas.DataFrame
        Columns: versus, case ('all' for the total), approaches, fuel_ml_ref, fuel_ml_other,
        saving_pct (100 * (other - ref) / other on summed fuel), time_s_ref, time_s_other.
    """
    keys = ["initial_speed_kmh", "time_to_green_s", "d_up_m", "d_down_m"]
    missing = set(keys + ["strategy", "case", "fuel_ml", "travel_time_s", "feasible"]) \
        - set(frame.columns)
    if missing:
        raise ValueError(f"frame lacks columns {sorted(missing)}")
    ref = frame[(frame["strategy"] == reference) & frame["feasible"]]
    out = []
    for other in [s for s in frame["strategy"].unique() if s != reference]:
        oth = frame[(frame["strategy"] == other) & frame["feasible"]]
        both = ref.merge(oth, on=keys, suffixes=("_ref", "_other"))
        groups = [("all", both)] + [(c, g) for c, g in both.groupby("case_ref", sort=True)]
        for case, g in groups:
            f_ref, f_oth = g["fuel_ml_ref"].sum(), g["fuel_ml_other"].sum()
            out.append({"versus": other, "case": case, "approaches": len(g),
                        "fuel_ml_ref": f_ref, "fuel_ml_other": f_oth,
                        "saving_pct": 100.0 * (f_oth - f_ref) / f_oth if f_oth else np.nan,
                        "time_s_ref": g["travel_time_s_ref"].sum(),
                        "time_s_other": g["travel_time_s_other"].sum()})
    return pd.DataFrame(out, columns=["versus", "case", "approaches", "fuel_ml_ref",
                                      "fuel_ml_other", "saving_pct", "time_s_ref",
                                      "time_s_other"])
