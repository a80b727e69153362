-- model: scenario
-- schema: main
-- description: The simulator scenarios (scenarios.csv): information given to the driver, traffic, road, lanes and grade.
-- column scenario: Scenario number (key of the simulator logs).
-- column information: Voice information given: none, recommended_speed_voice (an exact speed, e.g. "28 mph") or speed_change_voice ("increase speed", "decrease speed", "no change").
-- column traffic: Surrounding traffic (e.g. none, mild).
-- column road: Road type (e.g. uphill, downhill).
-- column lanes: Number of lanes (NULL when not given).
-- column grade: Roadway grade, rise/run (used for the bus power of each pass).
-- check: unique(scenario)
-- check: not_null(scenario, information, grade)
-- check: accepted_values(information: 'none', 'recommended_speed_voice', 'speed_change_voice')
with staged as (
    select * from build.stg_scenario where problem is null
),

final as (
    select scenario, information, traffic, road, lanes, grade from staged
)

select * from final order by scenario
