-- model: fuel_model_trip_metrics
-- schema: main
-- description: Accuracy of every fitted model per trip (fuel rates lag-aligned), from the evaluation pass's per-trip sums: the spread behind fuel_model_metrics, whose validation figures rest on a few held-back trips.
-- column scope: bus (one bus's model) or vehicle_type (pooled over the buses of a type).
-- column scope_id: bus_id or vehicle_type.
-- column model: convex, unconstrained, linear or opmode.
-- column split: calibration or validation (the trip's split).
-- column bus_id: Bus of the trip.
-- column trip_id: Trip.
-- column n: Samples evaluated (those with a lag-aligned fuel rate).
-- column rmse_mls: Root-mean-square error over the trip, mL/s.
-- column mae_mls: Mean absolute error over the trip, mL/s.
-- column fuel_error_pct: (predicted - measured) trip fuel over the evaluated samples, % of measured.
-- check: not_null(scope, scope_id, model, split, bus_id, trip_id, n)
-- check: unique(scope, scope_id, model, bus_id, trip_id)
-- check: accepted_values(model: 'convex', 'unconstrained', 'linear', 'opmode')
-- check: accepted_values(split: 'calibration', 'validation')
with per_trip as (
    -- sums per scope, model, split and trip from the evaluation pass (pipeline/fit_pass.py)
    select * from build.metric_trip_sums
),

final as (
    select
        scope,
        scope_id,
        model,
        split,
        bus_id,
        trip_id,
        cast(n as bigint) as n,
        round_sig(sqrt(sse / n) * 1000.0, 12) as rmse_mls,
        round_sig(sae / n * 1000.0, 12) as mae_mls,
        round_sig((sh - sy) / nullif(sy, 0) * 100.0, 12) as fuel_error_pct
    from per_trip
)

select * from final order by scope, scope_id, model, split, bus_id, trip_id
