-- model: sim_log_clean
-- schema: main
-- description: One row per clean simulator sample, in run (participant x scenario) and time order, with its duration, the Eco-Speed-Control area flag and the follow-percentage rules applied: eligible samples and whether the driver followed the advice.
-- column participant_id: Participant identifier.
-- column scenario: Scenario number (see table scenario).
-- column information: Voice information of the scenario (none, recommended_speed_voice, speed_change_voice).
-- column intersection: Intersection the sample belongs to (1 = first of the drive).
-- column time_s: Time since the run start, s.
-- column dt_s: Weight of the sample: time to the next sample of the run, s; the last sample of a run gets the run's median dt (0 for a one-sample run).
-- column distance_to_stopbar_m: Distance to the stop bar, m (positive before it, negative after).
-- column in_zone: True inside the Eco-Speed-Control area: -zone_downstream_m <= distance_to_stopbar_m <= zone_upstream_m.
-- column speed_mph: Speed, mph.
-- column signal_color: Signal colour: green, yellow or red.
-- column signal_phase: Signal phase as logged (text; NULL when not logged).
-- column throttle: Throttle as logged (NULL when not logged).
-- column acceleration_mps2: Acceleration as logged, m/s^2 (NULL when not logged).
-- column accel_mps2: Acceleration used for power: the logged value, else central differences of speed within the run (one-sided at the ends), m/s^2.
-- column recommended_speed_mph: Recommended speed given by voice, mph (recommended-speed scenarios; NULL when none).
-- column advice: Speed-change advice given by voice: increase, decrease or no change (speed-change scenario; NULL when none).
-- column speed_before_mph: Speed speed_change_window_s (1 s) earlier, linearly interpolated in time; NULL when the run has no sample that early.
-- column dv_mph: speed_mph - speed_before_mph (the speed change over the last window), mph.
-- column eligible: The sample counts in the follow percentage: in_zone and, in recommended-speed scenarios, a recommended speed present; in the speed-change scenario, advice present and a sample at least 1 s earlier in the run. Always false without information.
-- column follows: For eligible samples: |speed - recommended| <= recommended_speed_tolerance_mph; or increase and dv >= +speed_change_threshold_mph, decrease and dv <= -threshold, no change and |dv| < threshold. NULL when not eligible.
-- column source_file: Raw file of the sample.
-- column source_line: Line of the sample in its file (header = 1).
-- check: not_null(participant_id, scenario, information, intersection, time_s, dt_s, distance_to_stopbar_m, in_zone, speed_mph, signal_color, accel_mps2, eligible, source_file, source_line)
-- check: unique(participant_id, scenario, time_s)
-- check: unique(source_file, source_line)
-- check: expression(dt_s >= 0 AND speed_mph >= 0)
-- check: expression((follows IS NOT NULL) = eligible)
-- check: accepted_values(signal_color: 'green', 'yellow', 'red')
-- check: accepted_values(advice: 'increase', 'decrease', 'no change')
with clean as (
    -- usable staged rows less the later lines of a repeated time stamp
    select *
    from build.stg_sim_log
    anti join (select source_file, source_line from build.int_sim_log_ordered
               where is_duplicate) as d using (source_file, source_line)
    where reject_reason is null and file_problem is null
),

samples as (
    select
        c.participant_id, c.scenario, c.intersection, c.time_s, k.dt_s,
        c.distance_to_stopbar_m, c.speed_mph, c.signal_color, c.signal_phase, c.throttle,
        c.acceleration_mps2, k.accel_mps2, c.recommended_speed_mph, c.advice,
        k.speed_before_mph, c.source_file, c.source_line, s.information
    from clean as c
    join build.int_sim_log_kinematics as k using (row_id)
    join main.scenario as s using (scenario)
),

zoned as (
    select
        *,
        speed_mph - speed_before_mph as dv_mph,
        distance_to_stopbar_m between -getvariable('zone_downstream_m')
            and getvariable('zone_upstream_m') as in_zone
    from samples
),

eligibility as (
    select
        *,
        case information
            when 'recommended_speed_voice' then in_zone and recommended_speed_mph is not null
            when 'speed_change_voice' then in_zone and advice is not null
                                           and speed_before_mph is not null
            else false
        end as eligible
    from zoned
),

following as (
    -- 1e-9 mph absorbs decimal-to-binary error at the thresholds
    select
        *,
        case when eligible then
            case information
                when 'recommended_speed_voice' then
                    abs(speed_mph - recommended_speed_mph)
                        <= getvariable('recommended_speed_tolerance_mph') + 1e-9
                when 'speed_change_voice' then
                    case advice
                        when 'increase' then dv_mph >= getvariable('speed_change_threshold_mph') - 1e-9
                        when 'decrease' then dv_mph <= -getvariable('speed_change_threshold_mph') + 1e-9
                        when 'no change' then abs(dv_mph) < getvariable('speed_change_threshold_mph') - 1e-9
                    end
            end
        end as follows
    from eligibility
),

final as (
    select
        participant_id, scenario, information, intersection, time_s, dt_s,
        distance_to_stopbar_m, in_zone, speed_mph, signal_color, signal_phase, throttle,
        acceleration_mps2, accel_mps2, recommended_speed_mph, advice, speed_before_mph,
        dv_mph, eligible, follows, source_file, source_line
    from following
)

select * from final order by participant_id, scenario, time_s
