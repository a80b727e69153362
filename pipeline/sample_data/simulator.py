"""Deterministic synthetic driving-simulator study (study.md section 5).

Writes the raw files that a real simulator export provides, in the same contract:

- ``simulator/*.csv``: one file per participant x scenario (``P001_S5.csv``), plus a couple
  of files holding several runs of one participant (``P012_S1-S3.csv``). Columns are
  :data:`LOG_COLUMNS`; one row per logged sample (~10 Hz, irregular).
- ``scenarios.csv``: the nine scenarios of Table 3.
- ``surveys/pre_survey.csv``: demographics whose counts equal Table 4 exactly.
- ``surveys/post_survey.csv``: a few Likert answers per participant.
- ``SIMULATOR_SAMPLE.json``: what was generated, with the injected faults counted.

Nothing here writes the published results in: the following percentages, stops and
the intersection effect emerge from a small behaviour model, simulated at ~10 Hz for
every participant x scenario run:

- fixed-time signals per intersection (cycle, green, yellow, offset); each run starts at
  a random point of the signal clock, uniform over the common period of the three plans,
  so the phases met at the three intersections are jointly uniform (the cycles differ, so
  there is no green wave to favour one intersection);
- longitudinal dynamics from :mod:`pipeline.physics` (Rakha model, a passenger car):
  the driver chooses a wanted acceleration, turns it into throttle or brake with an
  imperfect sense of the grade, so uphill and downhill roads disturb speed holding;
- each driver has a preferred speed around the requested 30 mph, speed-control gain and
  noise, a reaction delay (0.5-2 s) to voice messages, a compliance propensity (a
  two-state comply / ignore process), a comfortable deceleration and a dilemma-zone
  threshold; drivers brake to stop at red, or at yellow when they can stop comfortably;
- the exact-speed voice ("28 mph") is tracked with a perception error of several mph
  (a driver has to map a number to the speedometer); the error and the compliance are
  worse at the first intersection of a drive and settle after it (learning); the
  speed-change voice ("increase" / "decrease" / "no change") only needs a direction: the
  driver eases off or presses on gently, and on "no change" keeps the speed they had;
- mild traffic: a lead vehicle, itself a driver without advice, that the subject follows
  with a simple IDM-type gap rule and that may turn off at an intersection.

The advice comes from :func:`eco_advice_speed_mph`, a small stand-in for the project's
Eco-CACC advisor.

Run ``python -m pipeline.sample_data.simulator OUT_DIR [--seed N]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv

from pipeline.config import SIMULATOR_MARKER
from pipeline.physics import (
    Vehicle,
    dynamics_accel_mps2,
    tractive_force_n,
    vehicle_resistance_n,
)
from pipeline.published import TABLE4_COUNTS
from pipeline.sample_data import atomic_path

DEFAULT_SEED = 20261213
MPS_PER_MPH = 0.44704
KMH_PER_MPS = 3.6

N_PARTICIPANTS = 70
SPEED_LIMIT_MPH = 30.0
"""The speed the participants were asked to drive (and the advisor's u_f)."""
ZONE_M = 200.0
"""Eco-speed-control zone: 200 m before to 200 m after each stop bar."""
LEAD_IN_M = 205.0
"""Logged distance before the first stop bar (and after the last one)."""
SPACING_M = 415.0
"""Distance between consecutive stop bars."""
N_INTERSECTIONS = 3
STOP_BARS_M = LEAD_IN_M + SPACING_M * np.arange(N_INTERSECTIONS)
ROUTE_END_M = STOP_BARS_M[-1] + LEAD_IN_M
MAX_STEPS = 4000
RED_MAX_DECEL_MPS2 = 4.5
"""Braking a driver accepts to stop at red; a driver who would need more goes on."""

# Fixed-time signals: cycle, green, yellow (red is the rest), offset (s).
SIGNAL_CYCLE_S = np.array([44.0, 43.5, 43.0])
SIGNAL_GREEN_S = np.array([27.0, 26.5, 26.0])
SIGNAL_YELLOW_S = np.array([3.0, 3.0, 3.0])
SIGNAL_OFFSET_S = np.array([0.0, 11.0, 23.0])

LOG_COLUMNS = [
    "participant_id", "scenario", "time_s", "intersection", "distance_to_stopbar_m",
    "speed_mph", "signal_color", "signal_phase", "throttle", "acceleration_mps2",
    "recommended_speed_mph", "advice",
]

SCENARIOS = pd.DataFrame({
    "scenario": range(1, 10),
    "information": ["none"] * 4 + ["recommended_speed_voice"] * 4 + ["speed_change_voice"],
    "traffic": ["none", "none", "mild", "mild"] * 2 + ["none"],
    "road": ["uphill", "downhill"] * 4 + ["uphill"],
    "lanes": [1, 1, 3, 3] * 2 + [1],
    "grade": [0.03, -0.03] * 4 + [0.03],
})
"""Table 3 of the study."""

# Table 4 (n = 70). Order of the labels is the order of the table.
DEMOGRAPHICS: dict[str, dict[str, int]] = TABLE4_COUNTS
"""Table 4 counts (study.md section 5), the single copy in :mod:`pipeline.published`."""


CAR = Vehicle(mass_kg=1450.0, drag_coefficient=0.30, frontal_area_m2=2.2, cr0=1.75,
              cr1=0.0328, cr2=4.575, driveline_efficiency=0.92, rotational_mass_factor=0.04,
              max_power_kw=110.0, tractive_axle_mass_kg=800.0, road_adhesion=0.7)
"""The simulator's passenger car (generic mid-size sedan)."""

INFO_NONE, INFO_EXACT, INFO_CHANGE = 0, 1, 2
ADVICE_LABELS = np.array(["", "increase", "decrease", "no change"], dtype=object)
COLOR_LABELS = np.array(["green", "yellow", "red"], dtype=object)


def eco_advice_speed_mph(distance_to_stopbar_m, time_to_green_s, speed_limit_mph=30.0,
                         green_remaining_s=0.0, min_speed_mph=20.0, max_speed_mph=35.0):
    """Advised speed (mph) of a simple eco-approach rule; NumPy-vectorised.

    Parameters
    ----------
    distance_to_stopbar_m : Distance to the stop bar, m (positive before it).
    time_to_green_s : Time until the start of the next green, s (when the light is green
        now, the start of the green after this one).
    speed_limit_mph : u_f, the speed to keep when the green can be made without slowing.
    green_remaining_s : Green time left now, s (0 when yellow or red).
    min_speed_mph, max_speed_mph : Bounds of the advice.

    Returns
    -------
    The speed limit after the stop bar or when the vehicle passes on green at the limit;
    the speed that reaches the bar as the green ends (up to ``max_speed_mph``) when that
    is slightly faster than the limit; otherwise the speed that arrives at the start of
    the next green, in [``min_speed_mph``, ``speed_limit_mph``].
    """
    d = np.asarray(distance_to_stopbar_m, dtype=float)
    t_green = np.maximum(np.asarray(time_to_green_s, dtype=float), 1e-6)
    g_rem = np.asarray(green_remaining_s, dtype=float)
    limit = speed_limit_mph * MPS_PER_MPH
    hurry = d / np.maximum(g_rem, 1e-6)
    arrive_at_green = np.clip(d / t_green, min_speed_mph * MPS_PER_MPH, limit)
    advice = np.where((g_rem > 0) & (hurry <= limit), limit,
                      np.where((g_rem > 0) & (hurry <= max_speed_mph * MPS_PER_MPH), hurry,
                               arrive_at_green))
    result = np.where(d <= 0, speed_limit_mph, advice / MPS_PER_MPH)
    return float(result) if result.ndim == 0 else result


def signal_state(signal_time_s, intersection_index):
    """Colour code (0 green, 1 yellow, 2 red), phase (s into the cycle), time to the next
    green start (s) and green remaining (s) of the fixed-time signals."""
    cycle = SIGNAL_CYCLE_S[intersection_index]
    green = SIGNAL_GREEN_S[intersection_index]
    yellow = SIGNAL_YELLOW_S[intersection_index]
    phase = np.mod(signal_time_s + SIGNAL_OFFSET_S[intersection_index], cycle)
    color = np.where(phase < green, 0, np.where(phase < green + yellow, 1, 2))
    return color, phase, cycle - phase, np.maximum(green - phase, 0.0)


@dataclass(frozen=True)
class BehaviourParams:
    """Population distribution of the driver model (tuning knobs, not target outputs)."""

    speed_bias_sd_mph: float = 1.2
    cruise_noise_mph: tuple[float, float] = (0.4, 1.2)
    cruise_noise_tau_s: float = 4.0
    reaction_s: tuple[float, float] = (0.5, 2.0)
    gain_per_s: tuple[float, float] = (0.35, 0.7)
    comfort_decel_mps2: tuple[float, float] = (1.6, 3.0)
    dilemma_decel_mps2: tuple[float, float] = (3.0, 4.5)
    stop_gap_m: tuple[float, float] = (1.5, 4.0)
    grade_compensation: tuple[float, float] = (0.6, 0.95)
    compliance_beta: tuple[float, float] = (20.0, 1.5)
    compliance_switch_s: float = 8.0
    exact_track_sd_mph: tuple[float, float] = (1.0, 2.8)
    exact_track_tau_s: float = 6.0
    learning_amount: tuple[float, float] = (0.5, 1.5)
    learning_scale: float = 0.3
    """Learning decays as exp(-n / scale), n = stop bars already passed in the drive."""
    first_compliance_drop: float = 0.15
    change_increase_mps2: tuple[float, float] = (0.3, 0.55)
    change_decrease_mps2: tuple[float, float] = (0.4, 0.8)
    hold_noise_mps2: float = 0.08
    headway_s: tuple[float, float] = (1.0, 1.8)
    lead_probability: float = 0.7
    lead_speed_mph: tuple[float, float] = (25.0, 31.0)
    lead_gap_m: tuple[float, float] = (25.0, 90.0)


def _drivers(rng: np.random.Generator, n: int, p: BehaviourParams) -> dict[str, np.ndarray]:
    def u(bounds):
        return rng.uniform(bounds[0], bounds[1], n)
    return {
        "speed_bias_mph": rng.normal(0.0, p.speed_bias_sd_mph, n),
        "cruise_noise_mph": u(p.cruise_noise_mph),
        "reaction_s": u(p.reaction_s),
        "gain_per_s": u(p.gain_per_s),
        "comfort_decel": u(p.comfort_decel_mps2),
        "dilemma_decel": u(p.dilemma_decel_mps2),
        "stop_gap_m": u(p.stop_gap_m),
        "grade_comp": u(p.grade_compensation),
        "compliance": rng.beta(p.compliance_beta[0], p.compliance_beta[1], n),
        "exact_sd_mph": u(p.exact_track_sd_mph),
        "learning": u(p.learning_amount),
        "change_increase": u(p.change_increase_mps2),
        "change_decrease": u(p.change_decrease_mps2),
        "headway_s": u(p.headway_s),
    }


def _simulate(rng: np.random.Generator, runs: pd.DataFrame, drivers: dict[str, np.ndarray],
              p: BehaviourParams) -> pd.DataFrame:
    """Simulate all runs at once (vectorised over runs); return the logged samples."""
    n_runs = len(runs)
    drv = runs["driver"].to_numpy()
    scenario = runs["scenario"].to_numpy()
    info = np.where(scenario <= 4, INFO_NONE, np.where(scenario <= 8, INFO_EXACT, INFO_CHANGE))
    grade_run = SCENARIOS.set_index("scenario").loc[scenario, "grade"].to_numpy()
    mild = SCENARIOS.set_index("scenario").loc[scenario, "traffic"].to_numpy() == "mild"

    # Lead vehicles: extra agents (drivers without advice) that are not logged.
    has_lead = mild & (rng.random(n_runs) < p.lead_probability)
    lead_of = np.flatnonzero(has_lead)
    n_lead = len(lead_of)
    n = n_runs + n_lead
    lead_params = _drivers(rng, n_lead, p)
    lead_params["speed_bias_mph"] = rng.uniform(*p.lead_speed_mph, n_lead) - SPEED_LIMIT_MPH
    lead_exit = rng.integers(0, N_INTERSECTIONS + 1, n_lead)  # turns off after this bar

    def agent(name):
        return np.concatenate([drivers[name][drv], lead_params[name]])

    bias = agent("speed_bias_mph")
    cruise_sd = agent("cruise_noise_mph") * MPS_PER_MPH
    gain = agent("gain_per_s")
    comfort = agent("comfort_decel")
    dilemma = agent("dilemma_decel")
    stop_gap = agent("stop_gap_m")
    comp = agent("grade_comp")
    compliance = agent("compliance")
    exact_sd = agent("exact_sd_mph") * MPS_PER_MPH
    learning = agent("learning")
    change_inc = agent("change_increase")
    change_dec = agent("change_decrease")
    headway = agent("headway_s")
    reaction = agent("reaction_s")
    info_a = np.concatenate([info, np.zeros(n_lead, dtype=int)])
    grade = np.concatenate([grade_run, grade_run[lead_of]])
    leader = np.full(n, -1)
    leader[lead_of] = n_runs + np.arange(n_lead)

    # Each run's own irregular clock and the point of the signal clock it starts at.
    dt_all = rng.uniform(0.08, 0.12, (MAX_STEPS, n_runs))
    dt_all = np.concatenate([dt_all, dt_all[:, lead_of]], axis=1)
    # Uniform over a whole common period of the signals, so that the phases met at the
    # three intersections are jointly uniform (no accidental coordination of the plans).
    common_period = float(np.lcm.reduce(np.round(SIGNAL_CYCLE_S * 10).astype(int))) / 10.0
    sig0 = rng.uniform(0.0, common_period, n_runs)
    sig0 = np.concatenate([sig0, sig0[lead_of]])
    lag_steps = np.maximum(1, np.round(reaction / 0.1).astype(int))

    cruise = (SPEED_LIMIT_MPH + bias) * MPS_PER_MPH
    x = np.zeros(n)
    x[n_runs:] = rng.uniform(*p.lead_gap_m, n_lead)
    v = cruise.copy()
    t = np.zeros(n)
    cruise_noise = rng.normal(0.0, 1.0, n) * cruise_sd
    track_err = rng.normal(0.0, 1.0, n)
    hold_noise = np.zeros(n)
    hold_speed = v.copy()  # the speed a driver keeps after hearing "no change"
    adv_prev = np.zeros(n, dtype=np.int8)
    complying = rng.random(n) < compliance
    gone = np.zeros(n, dtype=bool)  # lead vehicle turned off
    hist_rec = np.full((MAX_STEPS, n), np.nan)   # rounded advice the driver hears (m/s)
    hist_adv = np.zeros((MAX_STEPS, n), dtype=np.int8)
    cols = {k: [] for k in ("run", "t", "idx", "d", "v", "color", "phase", "thr", "acc",
                            "rec", "adv")}
    full_power = 3600.0 * CAR.gear_reduction * CAR.driveline_efficiency * CAR.max_power_kw
    arange = np.arange(n)

    for step in range(MAX_STEPS):
        active = x[:n_runs] < ROUTE_END_M
        if not active.any():
            break
        dt = dt_all[step]
        idx = np.clip(np.floor((x - STOP_BARS_M[0]) / SPACING_M + 0.5), 0,
                      N_INTERSECTIONS - 1).astype(int)
        d = STOP_BARS_M[idx] - x
        passed = np.clip(np.floor((x - STOP_BARS_M[0]) / SPACING_M) + 1, 0, N_INTERSECTIONS)
        color, phase, t_green, g_rem = signal_state(t + sig0, idx)
        in_zone = np.abs(np.round(d, 3)) <= ZONE_M  # as the logged distance reads

        eco = eco_advice_speed_mph(d, t_green, SPEED_LIMIT_MPH, g_rem) * MPS_PER_MPH
        rec_mph = np.where(in_zone & (info_a == INFO_EXACT), np.round(eco / MPS_PER_MPH), np.nan)
        diff_mph = (eco - v) / MPS_PER_MPH
        adv = np.where(in_zone & (info_a == INFO_CHANGE),
                       np.where(diff_mph > 1.0, 1, np.where(diff_mph < -1.0, 2, 3)), 0)
        hist_rec[step] = rec_mph * MPS_PER_MPH
        hist_adv[step] = adv
        heard = np.maximum(step - lag_steps, 0)
        rec_heard = hist_rec[heard, arange]
        adv_heard = hist_adv[heard, arange]
        hold_speed = np.where((adv_heard == 3) & (adv_prev != 3), v, hold_speed)
        adv_prev = adv_heard

        # Noise processes (Ornstein-Uhlenbeck, per agent).
        z = rng.standard_normal((3, n))
        a_c = dt / p.cruise_noise_tau_s
        cruise_noise += -a_c * cruise_noise + cruise_sd * np.sqrt(2 * a_c) * z[0]
        a_t = dt / p.exact_track_tau_s
        track_err += -a_t * track_err + np.sqrt(2 * a_t) * z[1]
        hold_noise += -(dt / 1.0) * hold_noise + p.hold_noise_mps2 * np.sqrt(2 * dt) * z[2]
        learn = np.exp(-passed / p.learning_scale)
        comply_p = compliance * np.where(info_a == INFO_EXACT,
                                         1.0 - p.first_compliance_drop * learn, 1.0)
        flip = rng.random(n)
        rate = dt / p.compliance_switch_s
        complying = np.where(complying, flip >= (1.0 - comply_p) * rate, flip < comply_p * rate)

        # Wanted acceleration: own cruise speed, or the advice.
        a_want = gain * (cruise + cruise_noise - v)
        exact_on = (info_a == INFO_EXACT) & complying & ~np.isnan(rec_heard)
        target_exact = rec_heard + track_err * exact_sd * (1.0 + learning * learn)
        a_want = np.where(exact_on, gain * (np.nan_to_num(target_exact) - v), a_want)
        change_on = (info_a == INFO_CHANGE) & complying & (adv_heard > 0)
        a_change = np.select([adv_heard == 1, adv_heard == 2], [change_inc, -change_dec],
                             gain * (hold_speed - v) + hold_noise)
        a_want = np.where(change_on, a_change, a_want)

        # Signals: stop at red, or at yellow when it can be done comfortably.
        room = np.maximum(d - stop_gap, 0.05)
        need = v * v / (2.0 * room)
        stopping = (d > 0) & ((color == 2) | ((color == 1) & (need <= dilemma))) \
            & (need <= RED_MAX_DECEL_MPS2)
        v_stop = np.sqrt(2.0 * comfort * np.maximum(d - stop_gap, 0.0))
        a_stop = np.where(v > v_stop, -np.maximum(need, 1.5 * (v - v_stop)), 1.5 * (v_stop - v))
        a_want = np.where(stopping, np.minimum(a_want, a_stop), a_want)

        # Lead vehicle (gap rule of the IDM type).
        has = leader >= 0
        lx = np.where(has, x[np.maximum(leader, 0)], np.inf)
        lv = np.where(has, v[np.maximum(leader, 0)], 0.0)
        lgone = np.where(has, gone[np.maximum(leader, 0)], True)
        gap = np.where(lgone, np.inf, np.maximum(lx - x - 4.5, 0.1))
        s_star = 2.5 + v * headway + v * (v - lv) / (2.0 * np.sqrt(1.5 * 2.0))
        a_cf = 1.5 * (1.0 - (np.maximum(s_star, 0.0) / gap) ** 2)
        a_want = np.minimum(a_want, a_cf)
        a_want = np.clip(a_want, -6.0, 2.5)

        # Throttle / brake with a perceived grade; the car answers to the real one.
        u_kmh = v * KMH_PER_MPS
        f_needed = CAR.mass_kg * a_want + vehicle_resistance_n(CAR, u_kmh, comp * grade)
        throttle = np.clip(f_needed * np.maximum(u_kmh, 1.0) / full_power, 0.0, 1.0)
        f_adh = tractive_force_n(CAR, u_kmh, 1.0)
        throttle = np.where(f_needed > f_adh, 1.0, throttle)
        throttle = np.where((v < 0.1) & (a_want <= 0.01), 0.0, throttle)  # holds the brake
        brake = np.maximum(-f_needed, 0.0) / CAR.mass_kg
        acc = dynamics_accel_mps2(CAR, np.maximum(u_kmh, 1.0), throttle, grade) - brake
        acc = np.where((v <= 0.0) & (acc < 0.0), 0.0, acc)

        rows = np.flatnonzero(active)
        cols["run"].append(rows)
        cols["t"].append(t[rows])
        cols["idx"].append(idx[rows] + 1)
        cols["d"].append(d[rows])
        cols["v"].append(v[rows])
        cols["color"].append(color[rows])
        cols["phase"].append(phase[rows])
        cols["thr"].append(throttle[rows])
        cols["acc"].append(acc[rows])
        cols["rec"].append(rec_mph[rows])
        cols["adv"].append(adv[rows])

        v_new = np.maximum(v + acc * dt, 0.0)
        x = x + 0.5 * (v + v_new) * dt
        v = v_new
        t = t + dt
        lead_bar = STOP_BARS_M[np.minimum(lead_exit, N_INTERSECTIONS - 1)]
        gone[n_runs:] |= (lead_exit < N_INTERSECTIONS) & (x[n_runs:] > lead_bar + 20.0)
    else:
        raise RuntimeError("simulation did not finish within MAX_STEPS")

    out = {k: np.concatenate(vals) for k, vals in cols.items()}
    order = np.argsort(out["run"], kind="stable")
    log = pd.DataFrame({k: vals[order] for k, vals in out.items()})
    return log


def _shuffled_labels(rng: np.random.Generator, counts: dict[str, int]) -> np.ndarray:
    labels = np.array([lab for lab, k in counts.items() for _ in range(k)], dtype=object)
    return labels[rng.permutation(len(labels))]


def _fixed3(values: np.ndarray) -> pa.Array:
    """Values rounded to 3 decimals as an Arrow decimal(18, 3) array.

    The CSV writer prints decimals with exactly 3 digits after the point, which makes the
    files byte-stable and fast to write (the unscaled integers are handed over as they are).
    """
    milli = np.round(np.asarray(values, dtype=float) * 1000.0).astype(np.int64)
    words = np.empty((len(milli), 2), dtype="<i8")  # 128-bit integers (little-endian host)
    words[:, 0] = milli
    words[:, 1] = np.where(milli < 0, -1, 0)
    return pa.Array.from_buffers(pa.decimal128(18, 3), len(milli),
                                 [None, pa.py_buffer(words.tobytes())])


def write_simulator_sample(out_dir: Path, seed: int = DEFAULT_SEED) -> dict:
    """Write out_dir/simulator/*.csv, out_dir/scenarios.csv, out_dir/surveys/pre_survey.csv,
    out_dir/surveys/post_survey.csv and out_dir/SIMULATOR_SAMPLE.json; return a summary dict.

    The output is byte-identical for the same seed.
    """
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    p = BehaviourParams()
    pids = [f"P{i:03d}" for i in range(1, N_PARTICIPANTS + 1)]

    # --- surveys ----------------------------------------------------------------------
    pre = pd.DataFrame({"participant_id": pids})
    for var, counts in DEMOGRAPHICS.items():
        pre[var] = _shuffled_labels(rng, counts)

    drivers = _drivers(rng, N_PARTICIPANTS, p)
    missing = int(rng.integers(0, N_PARTICIPANTS))
    logged = [i for i in range(N_PARTICIPANTS) if i != missing]

    def z(values):
        return (values - values.mean()) / values.std()
    z_exact, z_comp = z(drivers["exact_sd_mph"]), z(drivers["compliance"])
    useful_exact = np.clip(np.round(3.3 + 0.5 * z_comp - 0.6 * z_exact
                                    + rng.normal(0, 0.7, N_PARTICIPANTS)), 1, 5)
    useful_change = np.clip(np.round(3.9 + 0.5 * z_comp + rng.normal(0, 0.7, N_PARTICIPANTS)),
                            1, 5)
    distraction = np.clip(np.round(2.4 + 0.4 * z_exact + rng.normal(0, 0.8, N_PARTICIPANTS)),
                          1, 5)
    prefers = np.where(useful_change > useful_exact, "speed_change_voice",
                       np.where(useful_exact > useful_change, "recommended_speed_voice",
                                "no_preference"))
    post = pd.DataFrame({
        "participant_id": pids,
        "usefulness_exact_speed": useful_exact.astype(int),
        "usefulness_speed_change": useful_change.astype(int),
        "preferred_guidance": prefers,
        "distraction": distraction.astype(int),
    })

    # --- simulator logs ---------------------------------------------------------------
    runs = pd.DataFrame([(i, s) for i in logged for s in range(1, 10)],
                        columns=["driver", "scenario"])
    log = _simulate(rng, runs, drivers, p)

    # --- faults (rare, none fatal) ----------------------------------------------------
    n_runs = len(runs)
    run_of = log["run"].to_numpy()
    keep = np.ones(len(log), dtype=bool)
    faults: dict[str, object] = {}
    aborted_run = int(rng.choice(np.flatnonzero(runs["scenario"].to_numpy() == 5)))
    keep &= ~((run_of == aborted_run) & (log["idx"].to_numpy() == 3)
              & (log["d"].to_numpy() < ZONE_M + 5.0))
    faults["aborted_runs"] = [{"participant_id": pids[runs["driver"].iloc[aborted_run]],
                               "scenario": 5, "last_intersection_logged": 3,
                               "note": "run ended before the zone of intersection 3"}]
    gap_run = int(rng.integers(0, n_runs))
    gap_rows = np.flatnonzero(run_of == gap_run)[400:415]
    keep[gap_rows] = False
    faults["logging_gaps"] = [{"participant_id": pids[runs["driver"].iloc[gap_run]],
                               "scenario": int(runs["scenario"].iloc[gap_run]),
                               "rows_dropped": len(gap_rows)}]
    log = log[keep].reset_index(drop=True)
    run_of = log["run"].to_numpy()

    bad_rows = np.sort(rng.choice(len(log), 2, replace=False))
    bad_text = dict(zip(bad_rows.tolist(), ("ERR", "NaN"), strict=True))
    faults["unparseable_speed_rows"] = len(bad_text)
    dup_rows = np.sort(rng.choice(len(log), 2, replace=False))
    faults["duplicated_rows"] = len(dup_rows)

    # --- the table of the logs (values rounded to 3 decimals) -------------------------
    rec = log["rec"].to_numpy()
    body = pa.table({
        "participant_id": np.array(pids)[runs["driver"].to_numpy()[run_of]],
        "scenario": runs["scenario"].to_numpy()[run_of],
        "time_s": _fixed3(log["t"].to_numpy()),
        "intersection": log["idx"].to_numpy(),
        "distance_to_stopbar_m": _fixed3(log["d"].to_numpy()),
        "speed_mph": _fixed3(log["v"].to_numpy() / MPS_PER_MPH),
        "signal_color": COLOR_LABELS[log["color"].to_numpy()].astype(str),
        "signal_phase": _fixed3(log["phase"].to_numpy()),
        "throttle": _fixed3(log["thr"].to_numpy()),
        "acceleration_mps2": _fixed3(log["acc"].to_numpy()),
        "recommended_speed_mph": pa.array(np.nan_to_num(rec).astype(np.int64),
                                          mask=np.isnan(rec)),
        "advice": ADVICE_LABELS[log["adv"].to_numpy()].astype(str),
    })
    assert body.column_names == LOG_COLUMNS
    rows = np.insert(np.arange(len(log)), dup_rows + 1, dup_rows)  # a duplicate follows its row
    run_of = run_of[rows]

    # --- files ------------------------------------------------------------------------
    sim_dir = out_dir / "simulator"
    sim_dir.mkdir(parents=True, exist_ok=True)
    for old in sim_dir.glob("*.csv"):
        old.unlink()
    (out_dir / "surveys").mkdir(parents=True, exist_ok=True)

    multi = rng.choice(len(logged), 2, replace=False)
    multi_pids = {pids[logged[k]] for k in multi}
    files: dict[str, list[int]] = {}
    for r, (drv, scen) in enumerate(runs.itertuples(index=False)):
        pid = pids[drv]
        if pid in multi_pids and scen <= 3:
            files.setdefault(f"{pid}_S1-S3.csv", []).append(r)
        else:
            files[f"{pid}_S{scen}.csv"] = [r]
    starts = np.searchsorted(run_of, np.arange(n_runs + 1))
    header = (",".join(LOG_COLUMNS) + "\n").encode()
    options = pa_csv.WriteOptions(include_header=False, quoting_style="none")
    for name, rs in files.items():
        take = rows[np.concatenate([np.arange(starts[r], starts[r + 1]) for r in rs])]
        part = body.take(take)
        hit = np.flatnonzero(np.isin(take, bad_rows))
        if len(hit):
            speed = np.array(part["speed_mph"].cast(pa.string()).to_pylist(), dtype=object)
            for i in hit.tolist():
                speed[i] = bad_text[int(take[i])]
            part = part.set_column(LOG_COLUMNS.index("speed_mph"), "speed_mph",
                                   pa.array(speed.tolist(), pa.string()))
        with atomic_path(sim_dir / name) as tmp, open(tmp, "wb") as fh:
            fh.write(header)
            pa_csv.write_csv(part, fh, options)

    for frame, rel in ((SCENARIOS, "scenarios.csv"), (pre, "surveys/pre_survey.csv"),
                       (post, "surveys/post_survey.csv")):
        with atomic_path(out_dir / rel) as tmp:
            frame.to_csv(tmp, index=False, lineterminator="\n")

    summary = {
        "synthetic": True,
        "generator": "pipeline.sample_data.simulator",
        "seed": seed,
        "participants": N_PARTICIPANTS,
        "with_logs": len(logged),
        "missing_participant": pids[missing],
        "runs": n_runs,
        "files": len(files),
        "multi_run_files": sorted(k for k, rs in files.items() if len(rs) > 1),
        "rows": len(rows),
        "faults": faults,
        "design": {
            "speed_limit_mph": SPEED_LIMIT_MPH,
            "zone_m": ZONE_M,
            "stop_bars_m": STOP_BARS_M.tolist(),
            "route_end_m": float(ROUTE_END_M),
            "signals": [{"intersection": i + 1, "cycle_s": float(SIGNAL_CYCLE_S[i]),
                         "green_s": float(SIGNAL_GREEN_S[i]),
                         "yellow_s": float(SIGNAL_YELLOW_S[i]),
                         "offset_s": float(SIGNAL_OFFSET_S[i])} for i in range(N_INTERSECTIONS)],
        },
    }
    with atomic_path(out_dir / SIMULATOR_MARKER) as tmp:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.sample_data.simulator",
                                     description="Write the synthetic driving-simulator sample.")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args(argv)
    summary = write_simulator_sample(args.out_dir, args.seed)
    print(f"wrote {summary['rows']} rows in {summary['files']} files to {args.out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
