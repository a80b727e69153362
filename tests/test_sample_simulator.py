"""Tests of the synthetic driving-simulator sample (pipeline.sample_data.simulator).

The checks of the study's findings use a small pandas implementation written here, apart
from the generator and from the project's analysis, so that a wrong generator cannot
confirm itself.
"""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv
import pytest

from pipeline.sample_data.simulator import eco_advice_speed_mph, write_simulator_sample

ROOT = Path(__file__).resolve().parent.parent
SEED = 20261213

LOG_COLUMNS = ["participant_id", "scenario", "time_s", "intersection", "distance_to_stopbar_m",
               "speed_mph", "signal_color", "signal_phase", "throttle", "acceleration_mps2",
               "recommended_speed_mph", "advice"]

# study.md section 5, Table 3 and Table 4, typed in again on purpose.
TABLE_3 = [
    (1, "none", "none", "uphill", 1, 0.03),
    (2, "none", "none", "downhill", 1, -0.03),
    (3, "none", "mild", "uphill", 3, 0.03),
    (4, "none", "mild", "downhill", 3, -0.03),
    (5, "recommended_speed_voice", "none", "uphill", 1, 0.03),
    (6, "recommended_speed_voice", "none", "downhill", 1, -0.03),
    (7, "recommended_speed_voice", "mild", "uphill", 3, 0.03),
    (8, "recommended_speed_voice", "mild", "downhill", 3, -0.03),
    (9, "speed_change_voice", "none", "uphill", 1, 0.03),
]
TABLE_4 = {
    "gender": {"F": 41, "M": 29},
    "age_group": {"18-25": 23, "26-35": 20, "36-45": 8, "46-55": 10, "56-65": 9},
    "ethnicity": {"White": 11, "Black": 47, "Asian": 4, "Hispanic": 2, "Other": 6},
    "education": {"HS or less": 13, "College student": 7, "Associate": 4, "Bachelor": 17,
                  "Graduate": 26, "Professional": 3},
    "employment": {"Unemployed": 11, "Part time": 19, "Full time": 40},
    "license": {"No license": 2, "Learner": 6, "Class C": 59, "Class A": 3},
    "vehicle_type": {"Sedan": 40, "Midsize SUV": 11, "Large SUV": 5, "Hatchback": 2,
                     "Small truck": 3, "Crossover large truck": 2, "Large truck": 6,
                     "Other": 1},
    "income": {"<20K": 20, "20-30K": 9, "30-50K": 10, "50-75K": 13, "75-100K": 5,
               ">100K": 13},
    "adults": {"1": 24, "2": 28, "3": 10, "4+": 8},
    "children": {"0": 49, "1": 14, "2": 4, ">2": 3},
}
ZONE_M = 200.0
EXACT_TOLERANCE_MPH = 3.0
CHANGE_THRESHOLD_MPH = 0.5
STOP_MPH = 2.0
RUN = ["participant_id", "scenario"]
CELL = ["participant_id", "scenario", "intersection"]


def faults_total(summary: dict) -> int:
    f = summary["faults"]
    return (f["unparseable_speed_rows"] + f["duplicated_rows"] + len(f["aborted_runs"])
            + sum(g["rows_dropped"] for g in f["logging_gaps"]))


def tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(path.relative_to(folder).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@dataclass
class Sample:
    out: Path
    summary: dict
    cli: subprocess.Popen
    cli_out: Path


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """The sample written by the API; the command line writes it again meanwhile."""
    out = tmp_path_factory.mktemp("simulator_sample")
    cli_out = tmp_path_factory.mktemp("simulator_cli") / "sample"
    cli = subprocess.Popen([sys.executable, "-m", "pipeline.sample_data.simulator", str(cli_out)],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    summary = write_simulator_sample(out, seed=SEED)
    yield Sample(out, summary, cli, cli_out)
    if cli.poll() is None:
        cli.kill()
    cli.communicate()


@pytest.fixture(scope="module")
def raw_logs(sample) -> pd.DataFrame:
    """Every log row as written, with its file and whether the same line came earlier in
    that file; speed kept as text."""
    out = sample.out
    names, counts, bodies, repeated = [], [], [], []
    for path in sorted((out / "simulator").glob("*.csv")):
        header, body = path.read_bytes().split(b"\n", 1)
        assert header.decode().split(",") == LOG_COLUMNS, path.name
        names.append(path.name)
        counts.append(body.count(b"\n"))
        bodies.append(body)
        seen: set[bytes] = set()
        for line in body.splitlines():
            repeated.append(line in seen)
            seen.add(line)
    text = pa.string()
    table = pa_csv.read_csv(
        io.BytesIO(b"\n".join([header, *bodies])),
        convert_options=pa_csv.ConvertOptions(
            column_types={"participant_id": text, "scenario": pa.int64(), "speed_mph": text,
                          "signal_color": text, "recommended_speed_mph": pa.float64(),
                          "advice": text},
            strings_can_be_null=False))
    return table.to_pandas().assign(file=np.repeat(names, counts), repeated=repeated)


@pytest.fixture(scope="module")
def logs(raw_logs) -> pd.DataFrame:
    """Typed rows in the order written, exact duplicates and unparseable speeds dropped."""
    df = raw_logs[~raw_logs["repeated"]].drop(columns=["file", "repeated"])
    df = df.assign(speed_mph=pd.to_numeric(df["speed_mph"], errors="coerce"))
    return df.dropna(subset=["speed_mph"]).reset_index(drop=True)


# --- follow percentages and stops, implemented independently ---------------------------

def exact_speed_follow(logs: pd.DataFrame) -> pd.Series:
    """Share of zone samples within +-3 mph of the recommended speed, per cell."""
    z = logs[logs["recommended_speed_mph"].notna()]
    ok = (z["speed_mph"] - z["recommended_speed_mph"]).abs() <= EXACT_TOLERANCE_MPH
    return ok.groupby([z[c] for c in CELL]).mean()


def speed_change_follow(logs: pd.DataFrame) -> pd.Series:
    """Share of advised samples whose speed change over the last 1 s matches the advice."""
    parts = []
    for _, run in logs[logs["scenario"] == 9].groupby(RUN):
        back = pd.merge_asof(pd.DataFrame({"time_s": run["time_s"].to_numpy() - 1.0}),
                             run[["time_s", "speed_mph"]], on="time_s", direction="backward")
        parts.append(run.assign(dv=run["speed_mph"].to_numpy() - back["speed_mph"].to_numpy()))
    df = pd.concat(parts)
    df = df[(df["advice"] != "") & df["dv"].notna()]
    ok = np.select([df["advice"] == "increase", df["advice"] == "decrease"],
                   [df["dv"] >= CHANGE_THRESHOLD_MPH, df["dv"] <= -CHANGE_THRESHOLD_MPH],
                   df["dv"].abs() < CHANGE_THRESHOLD_MPH)
    return pd.Series(ok, index=df.index).groupby([df[c] for c in CELL]).mean()


def stops(logs: pd.DataFrame) -> pd.Series:
    """Whether the driver came to a stop (< 2 mph) in the zone, per cell."""
    z = logs[logs["distance_to_stopbar_m"].abs() <= ZONE_M]
    return z.groupby(CELL)["speed_mph"].min() < STOP_MPH


@pytest.fixture(scope="module")
def follow(logs):
    return exact_speed_follow(logs), speed_change_follow(logs)


# --- the files -----------------------------------------------------------------------

def test_summary_describes_the_sample(sample, raw_logs):
    out, summary = sample.out, sample.summary
    on_disk = json.loads((out / "SIMULATOR_SAMPLE.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    assert summary["synthetic"] is True
    assert summary["generator"] == "pipeline.sample_data.simulator"
    assert summary["seed"] == SEED
    assert summary["participants"] == 70 and summary["with_logs"] == 69
    assert summary["rows"] == len(raw_logs) < 700_000
    assert faults_total(summary) < 1e-3 * summary["rows"]
    assert summary["files"] == len(list((out / "simulator").glob("*.csv")))


def test_same_seed_gives_identical_bytes_through_the_cli(sample):
    stdout, stderr = sample.cli.communicate(timeout=300)
    assert sample.cli.returncode == 0, stderr
    assert "rows" in stdout
    assert tree_digest(sample.cli_out) == tree_digest(sample.out)


def test_scenarios_are_table_3(sample):
    out = sample.out
    got = pd.read_csv(out / "scenarios.csv")
    assert list(got.columns) == ["scenario", "information", "traffic", "road", "lanes", "grade"]
    assert [tuple(r) for r in got.itertuples(index=False)] == TABLE_3


def test_pre_survey_counts_equal_table_4(sample):
    out, summary = sample.out, sample.summary
    pre = pd.read_csv(out / "surveys" / "pre_survey.csv", dtype=str)  # default NA handling
    assert list(pre.columns) == ["participant_id", *TABLE_4]
    assert len(pre) == 70 and pre["participant_id"].is_unique
    assert not pre.isna().any().any()
    for var, counts in TABLE_4.items():
        assert pre[var].value_counts().to_dict() == counts, var
    assert summary["missing_participant"] in set(pre["participant_id"])


def test_post_survey_is_likert(sample):
    out = sample.out
    post = pd.read_csv(out / "surveys" / "post_survey.csv")
    assert len(post) == 70 and post["participant_id"].is_unique
    likert = [c for c in post.columns if c not in ("participant_id", "preferred_guidance")]
    assert len(likert) >= 3
    for col in likert:
        assert post[col].between(1, 5).all() and post[col].dtype.kind == "i", col
    assert set(post["preferred_guidance"]) <= {"recommended_speed_voice", "speed_change_voice",
                                               "no_preference"}


def test_69_participants_drive_all_nine_scenarios(sample, logs):
    summary = sample.summary
    ids = set(logs["participant_id"].unique())
    assert len(ids) == 69 and summary["missing_participant"] not in ids
    per = logs[RUN].drop_duplicates().groupby("participant_id")["scenario"].agg(sorted)
    assert all(v == list(range(1, 10)) for v in per)
    assert set(logs["intersection"].unique()) == {1, 2, 3}
    assert set(logs["signal_color"].unique()) == {"green", "yellow", "red"}
    assert logs["throttle"].between(0, 1).all()
    assert (logs["speed_mph"] >= 0).all()


def test_files_per_run_and_a_few_multi_run_files(sample, raw_logs):
    summary = sample.summary
    runs_per_file = raw_logs[["file", *RUN]].drop_duplicates().groupby("file").size()
    multi = sorted(runs_per_file[runs_per_file > 1].index)
    assert multi == summary["multi_run_files"] and 1 <= len(multi) <= 3
    single = raw_logs[~raw_logs["file"].isin(multi)]
    names = single["participant_id"] + "_S" + single["scenario"].astype(str) + ".csv"
    assert (names == single["file"]).all()


def test_recommended_speed_only_in_5_to_8_and_advice_only_in_9(logs):
    zone = logs["distance_to_stopbar_m"].abs() <= ZONE_M
    has_rec = logs["recommended_speed_mph"].notna()
    has_adv = logs["advice"] != ""
    assert set(logs.loc[has_rec, "scenario"].unique()) == {5, 6, 7, 8}
    assert set(logs.loc[has_adv, "scenario"].unique()) == {9}
    assert not (has_rec & ~zone).any() and not (has_adv & ~zone).any()
    assert has_rec[zone & logs["scenario"].between(5, 8)].all()
    assert has_adv[zone & (logs["scenario"] == 9)].all()
    rec = logs.loc[has_rec, "recommended_speed_mph"]
    assert (rec == rec.round()).all() and rec.between(20, 35).all()
    assert set(logs.loc[has_adv, "advice"].unique()) == {"increase", "decrease", "no change"}


def test_time_is_increasing_at_about_10_hz(logs):
    dt = logs.groupby(RUN)["time_s"].diff().dropna()
    assert (dt > 0).all()
    assert 0.095 < dt.median() < 0.105
    assert dt.between(0.079, 0.121).mean() > 0.999
    assert (logs.groupby(RUN)["time_s"].min() == 0).mean() > 0.99


def test_route_layout(logs, sample):
    summary = sample.summary
    aborted = {(a["participant_id"], a["scenario"]) for a in summary["faults"]["aborted_runs"]}
    g = logs.groupby(RUN)
    assert (g["intersection"].diff().dropna() >= 0).all()
    assert (logs.groupby(CELL)["distance_to_stopbar_m"].diff().dropna() <= 1e-9).all()
    first = g.first()
    assert (first["intersection"] == 1).all() and (first["distance_to_stopbar_m"] > ZONE_M).all()
    last = g.last().drop(index=list(aborted))
    assert (last["intersection"] == 3).all() and (last["distance_to_stopbar_m"] < -ZONE_M).all()


def test_faults_are_rare_and_counted(sample, raw_logs):
    summary = sample.summary
    faults = summary["faults"]
    bad_speed = pd.to_numeric(raw_logs["speed_mph"], errors="coerce").isna()
    assert bad_speed.sum() == faults["unparseable_speed_rows"] == 2
    assert set(raw_logs.loc[bad_speed, "speed_mph"].unique()) == {"ERR", "NaN"}
    assert raw_logs["repeated"].sum() == faults["duplicated_rows"] == 2
    for gap in faults["logging_gaps"]:
        run = raw_logs[(raw_logs["participant_id"] == gap["participant_id"])
                       & (raw_logs["scenario"] == gap["scenario"])]
        assert run["time_s"].diff().max() > 0.08 * (gap["rows_dropped"] + 1)


def test_one_cell_of_scenario_5_has_no_eligible_samples(follow, sample):
    exact, change = follow
    summary = sample.summary
    cells = exact.groupby(level="scenario").size().to_dict()
    assert cells == {5: 206, 6: 207, 7: 207, 8: 207}
    assert len(change) == 207
    (aborted,) = summary["faults"]["aborted_runs"]
    assert (aborted["participant_id"], 5, 3) not in exact.index


# --- the direction of the study's findings emerges -----------------------------------

def test_speed_change_advice_is_followed_more_than_exact_speed(follow):
    exact, change = follow
    assert 0.60 <= exact.mean() <= 0.80
    assert 0.72 <= change.mean() <= 0.88
    assert change.mean() > exact.mean() + 0.05
    scenario_5 = exact.xs(5, level="scenario")
    assert change.mean() > scenario_5.mean()


def test_exact_speed_following_is_lowest_at_the_first_intersection(follow):
    exact, change = follow
    by_int = exact.groupby(level="intersection").mean()
    assert by_int[1] < by_int[2] - 0.03 and by_int[1] < by_int[3] - 0.03
    assert abs(by_int[2] - by_int[3]) < abs(by_int[1] - by_int[2])
    change_by_int = change.groupby(level="intersection").mean()
    assert change_by_int.max() - change_by_int.min() < 0.06


def test_no_information_scenarios_stop_more(logs):
    stopped = stops(logs)
    rate = stopped.groupby(level="scenario").mean()
    assert rate[[1, 2, 3, 4]].mean() > rate[[5, 6, 7, 8]].mean()
    assert rate[[1, 2]].mean() > rate[[5, 6]].mean()
    assert rate[1] > rate[9]


# --- the advice rule -----------------------------------------------------------------

def test_eco_advice_speed_rule():
    mph = 0.44704
    # after the stop bar, and when the green is long enough: the speed limit
    assert eco_advice_speed_mph(-50.0, 20.0) == pytest.approx(30.0)
    assert eco_advice_speed_mph(100.0, 40.0, green_remaining_s=10.0) == pytest.approx(30.0)
    # red: arrive as the green starts
    assert eco_advice_speed_mph(150.0, 15.0) == pytest.approx(10.0 / mph)
    assert eco_advice_speed_mph(200.0, 5.0) == pytest.approx(30.0)
    assert eco_advice_speed_mph(100.0, 60.0) == pytest.approx(20.0)
    # green ending soon: a little faster, up to 35 mph; otherwise wait for the next green
    assert eco_advice_speed_mph(140.0, 40.0, green_remaining_s=10.0) == pytest.approx(14.0 / mph)
    assert eco_advice_speed_mph(200.0, 20.0, green_remaining_s=5.0) == pytest.approx(10.0 / mph)
    got = eco_advice_speed_mph(np.array([-1.0, 150.0]), np.array([3.0, 15.0]),
                               speed_limit_mph=25.0)
    assert got.tolist() == pytest.approx([25.0, 10.0 / mph])


def test_study_report_runs_on_the_sample_and_quarantines_its_faults(sample, tmp_path):
    # the main job on the bundled sample (the sample's fault files go line by line, the
    # others typed, in the same batches): every raw line is clean or quarantined, and the
    # sample's faults are the quarantined lines
    import duckdb

    from pipeline.study import run_study

    db = tmp_path / "warehouse.duckdb"
    run_study(sample.out, db, tmp_path / "reports")
    con = duckdb.connect(str(db), read_only=True)
    counts = con.execute("SELECT sum(raw_rows), sum(clean_rows), sum(rejected_rows) FROM "
                         "study_file_counts WHERE kind = 'simulator'").fetchall()[0]
    reasons = dict(con.execute("SELECT reason, count(*) FROM sim_log_rejects "
                               "GROUP BY 1").fetchall())
    n_clean = con.execute("SELECT count(*) FROM sim_log_clean").fetchall()[0][0]
    con.close()
    faults = sample.summary["faults"]
    assert counts[0] == sample.summary["rows"] == counts[1] + counts[2]
    assert n_clean == counts[1]
    assert reasons == {"unparseable speed": 1, "non-finite speed": 1,
                       "duplicate time_s in the run (first line kept)":
                       faults["duplicated_rows"]}
    assert (tmp_path / "reports" / "study.md").read_text().count("synthetic") >= 1
