-- model: follow_pct
-- schema: main
-- description: The unit of analysis: one follow percentage per participant x scenario x intersection, the time-weighted share of eligible samples that followed the advice. Cells without an eligible sample have no row (no follow percentage, not zero).
-- column participant_id: Participant identifier.
-- column scenario: Scenario number.
-- column intersection: Intersection (1-3).
-- column follow_pct: Sum of weight_s over following samples / sum of weight_s over eligible samples: a proportion 0-1, as in the paper's tables (weight_s = dt_s except before a logging gap, whose unobserved time counts neither way).
-- column eligible_s: Sum of weight_s (observed time) over the eligible samples of the cell, s.
-- column n_samples: Eligible samples of the cell.
-- check: unique(participant_id, scenario, intersection)
-- check: not_null(participant_id, scenario, intersection, follow_pct, eligible_s, n_samples)
-- check: expression(follow_pct >= 0 AND follow_pct <= 1 AND eligible_s > 0)
with eligible as (
    -- per intersection pass: the sums of weight_s over its eligible and following samples
    -- (build.sim_pass, summed in pipeline.study_clean.pass_stats)
    select participant_id, scenario, intersection, following_s, eligible_s, n_eligible
    from build.sim_pass
    where n_eligible > 0
),

final as (
    select
        participant_id,
        scenario,
        intersection,
        round_sig(following_s / eligible_s, 12) as follow_pct,
        round_sig(eligible_s, 12) as eligible_s,
        n_eligible as n_samples
    from eligible
    where eligible_s > 0
)

select * from final order by participant_id, scenario, intersection
