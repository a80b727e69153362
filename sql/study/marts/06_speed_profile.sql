-- model: speed_profile
-- schema: main
-- description: Mean speed against distance to the stop bar per scenario, in bins of speed_profile_bin_m over the Eco-Speed-Control area, pooled over intersections: first the time-weighted mean speed of each run and intersection in the bin, then the mean over those passes.
-- column scenario: Scenario number.
-- column information: Voice information of the scenario.
-- column distance_bin_m: Centre of the distance bin, m before the stop bar (negative after it).
-- column n_passes: Passes (participant x intersection) with samples in the bin.
-- column mean_speed_mph: Mean over passes of the pass's time-weighted mean speed in the bin, mph.
-- column sd_speed_mph: Standard deviation of those pass means, mph.
-- column mean_recommended_speed_mph: Mean over passes of the recommended speed in the bin, mph (NULL when no recommended speed was given).
-- check: unique(scenario, distance_bin_m)
-- check: not_null(scenario, distance_bin_m, n_passes, mean_speed_mph)
with per_pass as (
    -- per pass and bin: the time-weighted mean speed (build.sim_pass_bin, from
    -- pipeline.study_clean.bin_stats)
    select b.participant_id, b.scenario, s.information, b.intersection, b.distance_bin_m,
           b.speed_mph, b.recommended_speed_mph
    from build.sim_pass_bin as b
    join main.scenario as s using (scenario)
),

final as (
    select
        scenario,
        information,
        distance_bin_m,
        count(*) as n_passes,
        round_sig(avg(speed_mph), 12) as mean_speed_mph,
        round_sig(stddev_samp(speed_mph), 12) as sd_speed_mph,
        round_sig(avg(recommended_speed_mph), 12) as mean_recommended_speed_mph
    from per_pass
    group by scenario, information, distance_bin_m
)

select * from final order by scenario, distance_bin_m
