-- model: fuel_lag_scan
-- schema: main
-- description: Fuel-sensor lag scan per bus: correlation of the fuel rate lag_s seconds later with positive engine power; the lag with the highest correlation is chosen and used to align fuel with power.
-- column bus_id: Bus identifier.
-- column lag_s: Candidate lag of the fuel sensor behind power, s.
-- column correlation: Pearson correlation of fuel rate at t + lag_s with max(P(t), 0).
-- column n: Number of sample pairs.
-- column chosen: True for the lag used for this bus.
-- check: not_null(bus_id, lag_s)
-- check: unique(bus_id, lag_s)
-- check: expression(lag_s <= 10)
with pairs as (
    select bus_id, greatest(power_kw, 0.0) as p, f0, f1, f2, f3, f4, f5, f6, f7, f8, f9, f10
    from build.int_bus_log_power
),

agg as (
    select
        bus_id,
        corr(p, f0) as c0, count(f0) as n0,
        corr(p, f1) as c1, count(f1) as n1,
        corr(p, f2) as c2, count(f2) as n2,
        corr(p, f3) as c3, count(f3) as n3,
        corr(p, f4) as c4, count(f4) as n4,
        corr(p, f5) as c5, count(f5) as n5,
        corr(p, f6) as c6, count(f6) as n6,
        corr(p, f7) as c7, count(f7) as n7,
        corr(p, f8) as c8, count(f8) as n8,
        corr(p, f9) as c9, count(f9) as n9,
        corr(p, f10) as c10, count(f10) as n10
    from pairs
    group by bus_id
),

scan as (
    select bus_id, 0 as lag_s, c0 as correlation, n0 as n from agg
    union all
    select bus_id, 1 as lag_s, c1 as correlation, n1 as n from agg
    union all
    select bus_id, 2 as lag_s, c2 as correlation, n2 as n from agg
    union all
    select bus_id, 3 as lag_s, c3 as correlation, n3 as n from agg
    union all
    select bus_id, 4 as lag_s, c4 as correlation, n4 as n from agg
    union all
    select bus_id, 5 as lag_s, c5 as correlation, n5 as n from agg
    union all
    select bus_id, 6 as lag_s, c6 as correlation, n6 as n from agg
    union all
    select bus_id, 7 as lag_s, c7 as correlation, n7 as n from agg
    union all
    select bus_id, 8 as lag_s, c8 as correlation, n8 as n from agg
    union all
    select bus_id, 9 as lag_s, c9 as correlation, n9 as n from agg
    union all
    select bus_id, 10 as lag_s, c10 as correlation, n10 as n from agg
),

searched as (
    select *, round(correlation, 12) as correlation_rounded
    from scan
    where lag_s <= getvariable('max_lag_s')
),

best as (
    select bus_id, arg_max(lag_s, correlation_rounded) as best_lag
    from searched
    group by bus_id
),

final as (
    select
        s.bus_id,
        cast(s.lag_s as integer) as lag_s,
        s.correlation_rounded as correlation,
        s.n,
        s.lag_s = b.best_lag as chosen
    from searched as s
    join best as b using (bus_id)
)

select * from final order by bus_id, lag_s
