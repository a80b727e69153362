-- model: descriptives
-- schema: main
-- description: Follow percentage per scenario and intersection (and per scenario over all intersections, intersection NULL): N, mean, SD, SE and quartiles of the cell follow percentages.
-- column scenario: Scenario number.
-- column information: Voice information of the scenario.
-- column intersection: Intersection (NULL = all intersections of the scenario).
-- column n: Cells (participant x intersection) with a follow percentage.
-- column mean: Mean follow percentage (proportion 0-1).
-- column sd: Standard deviation (n - 1 denominator; NULL for n = 1).
-- column se: Standard error of the mean, sd / sqrt(n).
-- column min: Smallest follow percentage.
-- column q1: First quartile (linear interpolation).
-- column median: Median.
-- column q3: Third quartile (linear interpolation).
-- column max: Largest follow percentage.
-- check: unique(scenario, intersection)
-- check: not_null(scenario, information, n, mean)
with cells as (
    select f.*, s.information
    from main.follow_pct as f
    join main.scenario as s using (scenario)
),

grouped as (
    select
        scenario,
        information,
        intersection,
        count(*) as n,
        avg(follow_pct) as mean,
        stddev_samp(follow_pct) as sd,
        min(follow_pct) as min,
        quantile_cont(follow_pct, 0.25) as q1,
        quantile_cont(follow_pct, 0.5) as median,
        quantile_cont(follow_pct, 0.75) as q3,
        max(follow_pct) as max
    from cells
    group by grouping sets ((scenario, information, intersection), (scenario, information))
),

final as (
    select
        scenario,
        information,
        intersection,
        n,
        round_sig(mean, 12) as mean,
        round_sig(sd, 12) as sd,
        round_sig(sd / sqrt(n), 12) as se,
        min,
        round_sig(q1, 12) as q1,
        round_sig(median, 12) as median,
        round_sig(q3, 12) as q3,
        max
    from grouped
)

select * from final order by scenario, intersection nulls last
