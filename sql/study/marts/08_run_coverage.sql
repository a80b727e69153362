-- model: run_coverage
-- schema: main
-- description: One row per expected run (participant with simulator logs x scenario of the catalog): its intersection passes counted against the n_intersections every scenario of the catalog drives through (intersections 1..n), the intersections with no pass (an aborted run or a log ending early), and its logging gaps (intervals between consecutive samples longer than max_dt_s, anywhere in the run). Nothing here is dropped: the report lists every run with a missing pass or a gap.
-- column participant_id: Participant identifier.
-- column scenario: Scenario number.
-- column has_run: The run has clean samples (false: the whole run is missing).
-- column expected_passes: Intersections the scenario drives through (n_intersections).
-- column n_passes: Intersections with a pass (samples inside the Eco-Speed-Control area) in pass_energy.
-- column n_complete_passes: Of those, passes covering the whole area (pass_energy.complete).
-- column n_missing: expected_passes - n_passes.
-- column missing_intersections: Intersections without a pass, comma-separated in order (NULL when none).
-- column n_gaps: Logging gaps of the run (sim_log_clean.gap_after).
-- column gap_s: Summed length of the gap intervals, s (0 without a gap).
-- column max_gap_s: Longest gap interval, s (NULL without a gap).
-- check: unique(participant_id, scenario)
-- check: not_null(participant_id, scenario, has_run, expected_passes, n_passes, n_complete_passes, n_missing, n_gaps, gap_s)
-- check: expression(n_missing >= 0 AND n_missing = expected_passes - n_passes AND n_complete_passes <= n_passes AND (n_missing = 0) = (missing_intersections IS NULL))
with expected as (
    -- every scenario of the catalog for every participant with logs, at every intersection
    select p.participant_id, s.scenario, cast(i.intersection as integer) as intersection
    from main.participant as p
    cross join main.scenario as s
    cross join range(1, cast(getvariable('n_intersections') as bigint) + 1) as i(intersection)
    where p.has_logs
),

runs as (
    select distinct participant_id, scenario from build.sim_run
),

gaps as (
    -- the gaps of each run (rows before an interval longer than max_dt_s)
    select participant_id, scenario, count(*) as n_gaps, sum(dt_s) as gap_s,
        max(dt_s) as max_gap_s
    from main.sim_log_clean
    where gap_after
    group by participant_id, scenario
),

cells as (
    select e.participant_id, e.scenario, e.intersection,
        p.participant_id is not null as has_pass,
        coalesce(p.complete, false) as complete
    from expected as e
    left join main.pass_energy as p using (participant_id, scenario, intersection)
),

per_run as (
    select participant_id, scenario,
        cast(count(*) as bigint) as expected_passes,
        cast(count(*) filter (where has_pass) as bigint) as n_passes,
        cast(count(*) filter (where complete) as bigint) as n_complete_passes,
        string_agg(cast(intersection as varchar), ',' order by intersection)
            filter (where not has_pass) as missing_intersections
    from cells
    group by participant_id, scenario
),

final as (
    select
        c.participant_id,
        c.scenario,
        r.participant_id is not null as has_run,
        c.expected_passes,
        c.n_passes,
        c.n_complete_passes,
        c.expected_passes - c.n_passes as n_missing,
        c.missing_intersections,
        coalesce(g.n_gaps, 0) as n_gaps,
        round_sig(coalesce(g.gap_s, 0), 12) as gap_s,
        round_sig(g.max_gap_s, 12) as max_gap_s
    from per_run as c
    left join runs as r using (participant_id, scenario)
    left join gaps as g using (participant_id, scenario)
)

select * from final order by participant_id, scenario
