-- Macros shared by the models. Equation (9) (tractive_power_kw) and the operating-mode
-- bins (moves_opmode) are generated from pipeline/physics.py and pipeline/fuel_model.py
-- so that each is written once.

-- Great-circle distance between two WGS-84 points, m (haversine, mean Earth radius).
CREATE OR REPLACE MACRO haversine_m(lat1, lon1, lat2, lon2) AS
    2.0 * 6371008.8 * asin(sqrt(
        pow(sin(radians(lat2 - lat1) / 2.0), 2)
        + cos(radians(lat1)) * cos(radians(lat2)) * pow(sin(radians(lon2 - lon1) / 2.0), 2)
    ));

-- x rounded to d significant digits (stored results are rounded to 12 so that reruns are
-- byte-identical whatever order parallel aggregation added the terms in).
CREATE OR REPLACE MACRO round_sig(x, d) AS
    CASE WHEN x IS NULL OR x = 0 OR NOT isfinite(x) THEN x
         ELSE round(x, cast(d - ceil(log10(abs(x))) AS INTEGER)) END;
