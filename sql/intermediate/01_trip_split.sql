-- model: trip_split
-- schema: main
-- description: Calibration/validation split of whole trips per bus, deterministic: trips ordered by an MD5 hash of (salt, bus, trip); the first round(n * calibration_fraction) calibrate (at least one, and at least one trip validates when a bus has two or more).
-- column bus_id: Bus identifier.
-- column trip_id: Trip identifier.
-- column split: calibration or validation.
-- column n_samples: Clean samples in the trip.
-- column start_ts: First clean sample of the trip (UTC).
-- column duration_s: Time from first to last clean sample, s.
-- check: unique(bus_id, trip_id)
-- check: accepted_values(split: 'calibration', 'validation')
with trips as (
    select bus_id, trip_id, n_samples, t0, t1
    from build.trip_summary
),

ordered as (
    select
        *,
        row_number() over (
            partition by bus_id
            order by md5(getvariable('split_salt') || '|' || bus_id || '|' || trip_id), trip_id
        ) as trip_rank,
        count(*) over (partition by bus_id) as n_trips
    from trips
),

final as (
    select
        bus_id,
        trip_id,
        case
            when n_trips = 1 then 'calibration'
            when trip_rank <= greatest(1, least(n_trips - 1,
                     round(n_trips * getvariable('calibration_fraction'))))
                then 'calibration'
            else 'validation'
        end as split,
        n_samples,
        make_timestamp(cast(t0 * 1000000 as bigint)) as start_ts,
        t1 - t0 as duration_s
    from ordered
)

select * from final order by bus_id, trip_id
