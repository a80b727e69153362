-- model: fuel_model_metrics
-- schema: main
-- description: Accuracy of every fitted model per scope and split, from one pass over the clean rows (fuel rates lag-aligned) that sums errors per trip. Validation rows belong to trips the fit never saw.
-- column scope: bus (one bus's model) or vehicle_type (pooled over the buses of a type).
-- column scope_id: bus_id or vehicle_type.
-- column model: convex, unconstrained, linear or opmode.
-- column split: calibration or validation.
-- column n: Samples evaluated.
-- column r2: 1 - SSE/SST of the fuel rate (SST about the split's mean).
-- column rmse_mls: Root-mean-square error, mL/s.
-- column mae_mls: Mean absolute error, mL/s.
-- column slope: Slope of measured on predicted fuel rate (1 = unbiased scale).
-- column total_fuel_error_pct: (predicted - measured) total fuel over the split, % of measured.
-- column trip_fuel_mape_pct: Mean over trips of |predicted - measured| trip fuel, % of measured.
-- column n_trips: Trips evaluated.
-- column is_convex: True when the model's a2 > 0 (NULL for opmode, which is not a polynomial).
-- check: not_null(scope, scope_id, model, split, n)
-- check: unique(scope, scope_id, model, split)
-- check: accepted_values(model: 'convex', 'unconstrained', 'linear', 'opmode')
-- check: accepted_values(split: 'calibration', 'validation')
with per_trip as (
    -- sums per scope, model, split and trip from the evaluation pass (pipeline/fit_pass.py)
    select * from build.metric_trip_sums
),

totals as (
    -- added in trip order (an ordered aggregate): a plain sum adds rows in the order
    -- threads and batches deliver them, which moves the last bits between builds
    select
        scope, scope_id, model, split,
        sum(n) as n,
        count(*) as n_trips,
        sum(sy order by bus_id, trip_id) as sy,
        sum(sh order by bus_id, trip_id) as sh,
        sum(syy order by bus_id, trip_id) as syy,
        sum(shh order by bus_id, trip_id) as shh,
        sum(syh order by bus_id, trip_id) as syh,
        sum(sse order by bus_id, trip_id) as sse,
        sum(sae order by bus_id, trip_id) as sae,
        avg(abs(sh - sy) / nullif(sy, 0) order by bus_id, trip_id) as trip_fuel_ape
    from per_trip
    group by all
),

overall as (
    select
        scope, scope_id, model, split, n, n_trips,
        1.0 - sse / nullif(syy - sy * sy / n, 0) as r2,
        sqrt(sse / n) * 1000.0 as rmse_mls,
        sae / n * 1000.0 as mae_mls,
        (syh - sy * sh / n) / nullif(shh - sh * sh / n, 0) as slope,
        (sh - sy) / nullif(sy, 0) * 100.0 as total_fuel_error_pct,
        trip_fuel_ape * 100.0 as trip_fuel_mape_pct
    from totals
),

final as (
    select
        o.scope,
        o.scope_id,
        o.model,
        o.split,
        cast(o.n as bigint) as n,
        round_sig(o.r2, 12) as r2,
        round_sig(o.rmse_mls, 12) as rmse_mls,
        round_sig(o.mae_mls, 12) as mae_mls,
        round_sig(o.slope, 12) as slope,
        round_sig(o.total_fuel_error_pct, 12) as total_fuel_error_pct,
        round_sig(o.trip_fuel_mape_pct, 12) as trip_fuel_mape_pct,
        o.n_trips,
        case when o.model = 'opmode' then null else m.a2 > 0 end as is_convex
    from overall as o
    join main.fuel_model as m using (scope, scope_id, model)
)

select * from final order by scope, scope_id, model, split
