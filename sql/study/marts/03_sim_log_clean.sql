-- model: sim_log_clean
-- schema: main
-- description: One row per clean simulator sample, with its duration, the Eco-Speed-Control area flag and the follow-percentage rules applied: eligible samples and whether the driver followed the advice. A view over the rows stored as Parquet in data_clean/study_cache/ (cleaned in NumPy by pipeline.study_clean, one batch of files at a time); ORDER BY participant_id, scenario, time_s where order matters. Guaranteed by the cleaning (checked there, or by construction): unique (participant_id, scenario, time_s) and (source_file, source_line); dt_s >= 0; 0 <= weight_s <= dt_s; speed_mph >= 0; follows IS NOT NULL exactly when eligible; signal_color green, yellow or red; advice increase, decrease or no change.
-- materialized: view
-- column participant_id: Participant identifier.
-- column scenario: Scenario number (see table scenario).
-- column information: Voice information of the scenario (none, recommended_speed_voice, speed_change_voice).
-- column intersection: Intersection the sample belongs to (1 = first of the drive).
-- column time_s: Time since the run start, s.
-- column dt_s: Time to the next sample of the run, s; the last sample of a run gets the run's median dt (0 for a one-sample run). The weight of the time integrals of pass_energy (a logging gap bridged linearly there).
-- column weight_s: Observed time the sample stands for in follow percentages and speed profiles, s: dt_s, except before a logging gap (gap_after), where it is the run's median step and the rest of the interval is unobserved.
-- column gap_after: The interval to the next sample is a logging gap: dt_s > max_dt_s (rows lost in the log).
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
with stored as (
    -- the clean rows of the live store files (placeholder filled by the job)
    __STORED_CLEAN_ROWS__
),

final as (
    select
        participant_id, scenario, information, intersection, time_s, dt_s,
        -- the store holds the observed time only where it differs from dt_s (a gap)
        coalesce(gap_weight_s, dt_s) as weight_s,
        gap_weight_s is not null as gap_after,
        distance_to_stopbar_m, in_zone, speed_mph, signal_color, signal_phase, throttle,
        acceleration_mps2,
        -- the store holds the derived value only where none was logged
        coalesce(accel_derived_mps2, acceleration_mps2) as accel_mps2,
        recommended_speed_mph, advice, speed_before_mph,
        speed_mph - speed_before_mph as dv_mph,
        eligible, follows, source_file, source_line
    from stored
)

select * from final
