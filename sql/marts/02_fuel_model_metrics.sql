-- model: fuel_model_metrics
-- schema: main
-- description: Accuracy of every fitted model per scope and split, from a pass over the clean rows (fuel rates lag-aligned). Validation rows belong to trips the fit never saw.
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
with samples as (
    select
        bus_id, vehicle_type, trip_id, split, opmode,
        greatest(power_kw, 0.0) as p,
        fuel_rate_aligned_lps as y
    from main.bus_log_clean
    where fuel_rate_aligned_lps is not null
),

scoped as (
    select 'bus' as scope, bus_id as scope_id, trip_id, split, opmode, p, y from samples
    union all
    select 'vehicle_type', vehicle_type, trip_id, split, opmode, p, y from samples
),

predicted as materialized (
    select
        s.scope, s.scope_id, m.model, s.split, s.trip_id, s.y,
        case
            when m.model = 'opmode' then coalesce(o.fuel_rate_lps, fallback.fuel_rate_lps)
            else m.a0 + m.a1 * s.p + m.a2 * s.p * s.p
        end as yhat
    from scoped as s
    join main.fuel_model as m on m.scope = s.scope and m.scope_id = s.scope_id
    left join main.fuel_model_opmode as o
        on m.model = 'opmode' and o.scope = s.scope and o.scope_id = s.scope_id
        and o.opmode = s.opmode
    left join main.fuel_model_opmode as fallback
        on m.model = 'opmode' and fallback.scope = s.scope and fallback.scope_id = s.scope_id
        and fallback.opmode = -1
),

per_trip as (
    select scope, scope_id, model, split, trip_id, sum(y) as fuel, sum(yhat) as fuel_hat
    from predicted
    group by all
),

trip_errors as (
    select
        scope, scope_id, model, split,
        count(*) as n_trips,
        avg(abs(fuel_hat - fuel) / nullif(fuel, 0)) * 100.0 as trip_fuel_mape_pct
    from per_trip
    group by all
),

overall as (
    select
        scope, scope_id, model, split,
        count(*) as n,
        1.0 - sum(pow(y - yhat, 2)) / nullif(var_pop(y) * count(*), 0) as r2,
        sqrt(avg(pow(y - yhat, 2))) * 1000.0 as rmse_mls,
        avg(abs(y - yhat)) * 1000.0 as mae_mls,
        covar_pop(yhat, y) / nullif(var_pop(yhat), 0) as slope,
        (sum(yhat) - sum(y)) / nullif(sum(y), 0) * 100.0 as total_fuel_error_pct
    from predicted
    group by all
),

final as (
    select
        o.scope,
        o.scope_id,
        o.model,
        o.split,
        o.n,
        round_sig(o.r2, 12) as r2,
        round_sig(o.rmse_mls, 12) as rmse_mls,
        round_sig(o.mae_mls, 12) as mae_mls,
        round_sig(o.slope, 12) as slope,
        round_sig(o.total_fuel_error_pct, 12) as total_fuel_error_pct,
        round_sig(t.trip_fuel_mape_pct, 12) as trip_fuel_mape_pct,
        t.n_trips,
        case when o.model = 'opmode' then null else m.a2 > 0 end as is_convex
    from overall as o
    join trip_errors as t using (scope, scope_id, model, split)
    join main.fuel_model as m using (scope, scope_id, model)
)

select * from final order by scope, scope_id, model, split
