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

coefficients as (
    select
        scope, scope_id,
        max(a0) filter (model = 'convex') as c0, max(a1) filter (model = 'convex') as c1,
        max(a2) filter (model = 'convex') as c2,
        max(a0) filter (model = 'unconstrained') as u0,
        max(a1) filter (model = 'unconstrained') as u1,
        max(a2) filter (model = 'unconstrained') as u2,
        max(a0) filter (model = 'linear') as l0, max(a1) filter (model = 'linear') as l1,
        max(a2) filter (model = 'linear') as l2
    from main.fuel_model
    group by scope, scope_id
),

opmode_means as (
    select o.scope, o.scope_id, o.opmode, o.fuel_rate_lps
    from main.fuel_model_opmode as o
),

-- one row per sample with the predictions of all eight (scope x model) fits; streamed,
-- never materialized
predicted as (
    select
        s.bus_id, s.vehicle_type, s.trip_id, s.split, s.y,
        vt_cpfm_fuel_rate_lps(s.p, b.c0, b.c1, b.c2) as bus_convex,
        vt_cpfm_fuel_rate_lps(s.p, b.u0, b.u1, b.u2) as bus_unconstrained,
        vt_cpfm_fuel_rate_lps(s.p, b.l0, b.l1, b.l2) as bus_linear,
        coalesce(bo.fuel_rate_lps, bf.fuel_rate_lps) as bus_opmode,
        vt_cpfm_fuel_rate_lps(s.p, t.c0, t.c1, t.c2) as vehicle_type_convex,
        vt_cpfm_fuel_rate_lps(s.p, t.u0, t.u1, t.u2) as vehicle_type_unconstrained,
        vt_cpfm_fuel_rate_lps(s.p, t.l0, t.l1, t.l2) as vehicle_type_linear,
        coalesce(tbo.fuel_rate_lps, tbf.fuel_rate_lps) as vehicle_type_opmode
    from samples as s
    join coefficients as b on b.scope = 'bus' and b.scope_id = s.bus_id
    join coefficients as t on t.scope = 'vehicle_type' and t.scope_id = s.vehicle_type
    left join opmode_means as bo
        on bo.scope = 'bus' and bo.scope_id = s.bus_id and bo.opmode = s.opmode
    left join opmode_means as bf
        on bf.scope = 'bus' and bf.scope_id = s.bus_id and bf.opmode = -1
    left join opmode_means as tbo
        on tbo.scope = 'vehicle_type' and tbo.scope_id = s.vehicle_type and tbo.opmode = s.opmode
    left join opmode_means as tbf
        on tbf.scope = 'vehicle_type' and tbf.scope_id = s.vehicle_type and tbf.opmode = -1
),

long as (
    select
        case when name like 'bus\_%' escape '\' then 'bus' else 'vehicle_type' end as scope,
        case when name like 'bus\_%' escape '\' then bus_id else vehicle_type end as scope_id,
        regexp_replace(name, '^(bus|vehicle_type)_', '') as model,
        split, trip_id, y, yhat
    from predicted
    unpivot (yhat for name in (bus_convex, bus_unconstrained, bus_linear, bus_opmode,
                               vehicle_type_convex, vehicle_type_unconstrained,
                               vehicle_type_linear, vehicle_type_opmode))
),

-- sums per trip: everything the metrics need (one pass)
per_trip as (
    select
        scope, scope_id, model, split, trip_id,
        count(*) as n,
        sum(y) as sy, sum(yhat) as sh,
        sum(y * y) as syy, sum(yhat * yhat) as shh, sum(y * yhat) as syh,
        sum((y - yhat) * (y - yhat)) as sse, sum(abs(y - yhat)) as sae
    from long
    group by all
),

overall as (
    select
        scope, scope_id, model, split,
        sum(n) as n,
        count(*) as n_trips,
        1.0 - sum(sse) / nullif(sum(syy) - sum(sy) * sum(sy) / sum(n), 0) as r2,
        sqrt(sum(sse) / sum(n)) * 1000.0 as rmse_mls,
        sum(sae) / sum(n) * 1000.0 as mae_mls,
        (sum(syh) - sum(sy) * sum(sh) / sum(n))
            / nullif(sum(shh) - sum(sh) * sum(sh) / sum(n), 0) as slope,
        (sum(sh) - sum(sy)) / nullif(sum(sy), 0) * 100.0 as total_fuel_error_pct,
        avg(abs(sh - sy) / nullif(sy, 0)) * 100.0 as trip_fuel_mape_pct
    from per_trip
    group by all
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
