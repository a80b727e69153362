-- model: int_sim_log_kinematics
-- schema: build
-- description: Per clean simulator sample (row_id of build.stg_sim_log; narrow: sim_log_clean joins it to the staged values), its duration dt_s (time to the next sample; the last sample of a run gets the run's median dt), acceleration (logged, else central differences of speed) and the speed speed_change_window_s earlier, linearly interpolated in time between the two samples around that instant (ASOF join).
-- check: not_null(row_id, dt_s, accel_mps2)
with clean as (
    select participant_id, scenario, time_s, speed_mph, acceleration_mps2, row_id
    from build.stg_sim_log
    anti join (select source_file, source_line from build.int_sim_log_ordered
               where is_duplicate) as d using (source_file, source_line)
    where reject_reason is null and file_problem is null
),

runs as (
    -- windows run over narrow rows (a numeric run id, no text payload): much faster
    select
        participant_id,
        scenario,
        cast(row_number() over (order by participant_id, scenario) as integer) as run_id
    from (select distinct participant_id, scenario from clean)
),

narrow as (
    select r.run_id, c.time_s, c.speed_mph, c.acceleration_mps2, c.row_id
    from clean as c join runs as r using (participant_id, scenario)
),

neighbours as (
    select
        run_id, time_s, speed_mph, acceleration_mps2, row_id,
        lag(time_s) over w as t_prev,
        lead(time_s) over w as t_next,
        lag(speed_mph) over w as v_prev,
        lead(speed_mph) over w as v_next,
        min(time_s) over (partition by run_id) as t_first
    from narrow
    window w as (partition by run_id order by time_s)
),

run_spacing as (
    select run_id, median(t_next - time_s) as dt_median from neighbours group by run_id
),

spacing as (
    select
        n.*,
        coalesce(
            t_next - time_s,
            r.dt_median,
            0.0
        ) as dt_s,
        coalesce(
            acceleration_mps2,
            (coalesce(v_next, speed_mph) - coalesce(v_prev, speed_mph)) * 0.44704
                / nullif(coalesce(t_next, time_s) - coalesce(t_prev, time_s), 0),
            0.0
        ) as accel_mps2
    from neighbours as n
    join run_spacing as r using (run_id)
),

earlier as (
    -- the latest sample at or before time_s - window (1e-9 s absorbs decimal-to-binary
    -- error); both sides narrow, keyed by (run_id, time_s), unique after the duplicates
    select a.run_id, a.time_s, b.time_s as t0, b.speed_mph as v0, b.t_next as t1,
           b.v_next as v1
    from (select run_id, time_s from neighbours) as a
    asof left join (select run_id, time_s, speed_mph, t_next, v_next from neighbours) as b
        on a.run_id = b.run_id
        and a.time_s - getvariable('speed_change_window_s') + 1e-9 >= b.time_s
),

interpolated as (
    select
        s.row_id,
        s.dt_s,
        s.accel_mps2,
        case
            when s.time_s - getvariable('speed_change_window_s') < s.t_first - 1e-9 then null
            when e.t1 is null or e.t1 <= e.t0 then e.v0
            else e.v0 + (e.v1 - e.v0) * greatest(0.0, least(1.0,
                (s.time_s - getvariable('speed_change_window_s') - e.t0) / (e.t1 - e.t0)))
        end as speed_before_mph
    from spacing as s
    join earlier as e using (run_id, time_s)
),

final as (
    select row_id, dt_s, accel_mps2, speed_before_mph
    from interpolated
)

select * from final
