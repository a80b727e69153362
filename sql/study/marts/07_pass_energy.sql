-- model: pass_energy
-- schema: main
-- description: One row per intersection pass (participant x scenario x intersection, samples inside the Eco-Speed-Control area): travel time, speeds, stops and the energy a diesel bus would use on the driven speed trace (power from equations (3) and (9) with the scenario grade; fuel from the convex VT-CPFM model of table energy_model), integrated with dt_s.
-- column participant_id: Participant identifier.
-- column scenario: Scenario number.
-- column information: Voice information of the scenario.
-- column traffic: Traffic of the scenario.
-- column road: Road of the scenario.
-- column grade: Grade used for power, rise/run (the scenario's).
-- column intersection: Intersection (1-3).
-- column n_samples: Samples of the pass.
-- column duration_s: Sum of dt_s over the pass (elapsed time, logging gaps included), s.
-- column distance_covered_m: Largest minus smallest distance_to_stopbar_m of the pass, m.
-- column complete: The pass covers the whole area: it starts within pass_complete_tolerance_m of zone_upstream_m and ends within it of -zone_downstream_m.
-- column min_speed_mph: Lowest speed of the pass, mph.
-- column mean_speed_mph: Time-weighted mean speed, mph (over a logging gap, speed linear between the samples on either side).
-- column stops: Number of stops: runs of consecutive samples below stop_speed_mph (a pass starting stopped counts one; a stop entirely inside a logging gap is not seen).
-- column stopped_s: Time below stop_speed_mph, s (over a logging gap, the share of it the linear speed is below).
-- column fuel_ml: Bus fuel over the pass, mL: sum of FC(P) * dt_s with FC = a0 + a1 P + a2 P^2 (P >= 0), a0 (P < 0); over a logging gap the trapezoid (FC here + FC at the run's next sample) / 2 * dt_s.
-- column positive_energy_kwh: Sum of max(P, 0) * dt_s, kWh (tractive energy of the bus at the wheels / eta; trapezoid over a logging gap).
-- column n_gaps: Logging gaps of the pass: samples whose interval to the next sample exceeds max_dt_s.
-- column gap_s: Summed length of those intervals, s (0 without a gap).
-- column has_follow_pct: The pass has a follow percentage (table follow_pct).
-- check: unique(participant_id, scenario, intersection)
-- check: not_null(participant_id, scenario, information, intersection, n_samples, duration_s, min_speed_mph, stops, fuel_ml, complete, n_gaps, gap_s)
-- check: expression(fuel_ml >= 0 AND stops >= 0 AND n_gaps >= 0 AND gap_s >= 0 AND gap_s <= duration_s)
with passes as (
    -- per pass: sums over its samples in time order (build.sim_pass, from
    -- pipeline.study_clean.pass_stats: power from equation (9) with the scenario grade,
    -- fuel from equation (8), the same Python the SQL macros are generated from)
    select p.*, s.information, s.traffic, s.road, s.grade
    from build.sim_pass as p
    join main.scenario as s using (scenario)
),

final as (
    select
        p.participant_id, p.scenario, p.information, p.traffic, p.road, p.grade,
        p.intersection, p.n_samples,
        round_sig(p.duration_s, 12) as duration_s,
        round_sig(p.d_max_m - p.d_min_m, 12) as distance_covered_m,
        p.d_max_m >= getvariable('zone_upstream_m') - getvariable('pass_complete_tolerance_m')
            and p.d_min_m <= -getvariable('zone_downstream_m')
                + getvariable('pass_complete_tolerance_m') as complete,
        p.min_speed_mph,
        round_sig(p.mean_speed_mph, 12) as mean_speed_mph,
        p.stops,
        round_sig(p.stopped_s, 12) as stopped_s,
        round_sig(p.fuel_ml, 12) as fuel_ml,
        round_sig(p.positive_energy_kwh, 12) as positive_energy_kwh,
        p.n_gaps,
        round_sig(p.gap_s, 12) as gap_s,
        f.participant_id is not null as has_follow_pct
    from passes as p
    left join main.follow_pct as f using (participant_id, scenario, intersection)
)

select * from final order by participant_id, scenario, intersection
