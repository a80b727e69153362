"""Published numbers of the driving-simulator study, as plain Python data.

Source: /work/shared/reference/study.md, section 5 ("Driving-simulator study (manual
Eco-CACC mode)"): the Table 4 demographics paragraph and the SPSS output of Tables 5-9.
Values are copied exactly as printed; ``*_decimals`` fields record how many decimals
were printed, so tests can bound the rounding error of anything recomputed from them.
SPSS prints ``.000`` for p < .0005; such p-values are stored as ``0.0``.

Unit of analysis (study.md): one follow percentage per participant x scenario x
intersection.
"""

from __future__ import annotations

from dataclasses import dataclass

N_PARTICIPANTS = 70
"""Participants in the simulator study (Table 4 n)."""


@dataclass(frozen=True)
class PublishedGroup:
    """One row of a published descriptives table.

    Attributes
    ----------
    label : str
        Group label (intersection "1"/"2"/"3", or the voice-guidance condition).
    n : int
        Number of follow-percentage observations.
    mean, sd : float
        Mean and SD of the follow percentage (a proportion, 0-1).
    se : float or None
        Standard error of the mean as printed, if the table printed it.
    scenarios : tuple of int
        Scenarios (study.md section 5 scenario table) pooled into this group.
    """

    label: str
    n: int
    mean: float
    sd: float
    se: float | None
    scenarios: tuple[int, ...]


@dataclass(frozen=True)
class PublishedTTest:
    """A published independent-samples t-test (SPSS), e.g. Table 5."""

    table: str
    description: str
    groups: tuple[PublishedGroup, PublishedGroup]
    t_equal_var: float
    t_unequal_var: float
    p_two_tailed: float
    mean_decimals: int
    sd_decimals: int
    stat_decimals: int
    p_decimals: int


@dataclass(frozen=True)
class PublishedAnova:
    """A published one-way ANOVA (SPSS), e.g. Tables 6 and 8."""

    table: str
    description: str
    groups: tuple[PublishedGroup, ...]
    f: float
    p: float
    mean_decimals: int
    sd_decimals: int
    se_decimals: int
    stat_decimals: int
    p_decimals: int


@dataclass(frozen=True)
class PublishedTukeyRow:
    """One published Tukey HSD row: ``mean_diff = mean_i - mean_j`` (SPSS "I - J")."""

    group_i: str
    group_j: str
    mean_diff: float
    se: float
    p: float


@dataclass(frozen=True)
class PublishedTukey:
    """A published Tukey HSD table (SPSS), e.g. Tables 7 and 9."""

    table: str
    anova_table: str
    rows: tuple[PublishedTukeyRow, ...]
    diff_decimals: int
    se_decimals: int
    p_decimals: int


RECOMMENDED_SPEED_SCENARIOS = (5, 6, 7, 8)
"""Scenarios with the exact recommended-speed voice ("28 mph")."""
SPEED_CHANGE_SCENARIOS = (9,)
"""Scenario with the speed-change voice ("increase/decrease speed", "no change")."""

# Table 5 -- independent t-test, follow percentage, uphill / no traffic / one lane.
TABLE5 = PublishedTTest(
    table="Table 5",
    description="follow percentage, recommended speed voice (scenario 5) vs speed change "
                "voice (scenario 9); uphill, no traffic, one lane",
    groups=(
        PublishedGroup("recommended speed voice", 206, 0.6957, 0.16118, None, (5,)),
        PublishedGroup("speed change voice", 207, 0.8070, 0.10656, None, (9,)),
    ),
    t_equal_var=-8.284,
    t_unequal_var=-8.276,
    p_two_tailed=0.0,  # printed .000
    mean_decimals=4,
    sd_decimals=5,
    stat_decimals=3,
    p_decimals=3,
)

# Table 6 -- one-way ANOVA of follow percentage by intersection, recommended-speed voice.
TABLE6 = PublishedAnova(
    table="Table 6",
    description="follow percentage by intersection, recommended speed voice scenarios 5-8",
    groups=(
        PublishedGroup("1", 274, 0.648, 0.238, 0.014, RECOMMENDED_SPEED_SCENARIOS),
        PublishedGroup("2", 275, 0.735, 0.147, 0.009, RECOMMENDED_SPEED_SCENARIOS),
        PublishedGroup("3", 274, 0.728, 0.152, 0.009, RECOMMENDED_SPEED_SCENARIOS),
    ),
    f=18.788,
    p=0.0,  # printed .000
    mean_decimals=3,
    sd_decimals=3,
    se_decimals=3,
    stat_decimals=3,
    p_decimals=3,
)

# Table 7 -- Tukey HSD for Table 6.
TABLE7 = PublishedTukey(
    table="Table 7",
    anova_table="Table 6",
    rows=(
        PublishedTukeyRow("1", "2", -0.08657, 0.01567, 0.0),  # p printed .000
        PublishedTukeyRow("1", "3", -0.07942, 0.01568, 0.0),  # p printed .000
        PublishedTukeyRow("2", "3", 0.00714, 0.01567, 0.892),
    ),
    diff_decimals=5,
    se_decimals=5,
    p_decimals=3,
)

# Table 8 -- one-way ANOVA of follow percentage by intersection, speed-change voice.
TABLE8 = PublishedAnova(
    table="Table 8",
    description="follow percentage by intersection, speed change voice scenario 9",
    groups=(
        PublishedGroup("1", 69, 0.8088, 0.09744, 0.01173, SPEED_CHANGE_SCENARIOS),
        PublishedGroup("2", 69, 0.8151, 0.11090, 0.01335, SPEED_CHANGE_SCENARIOS),
        PublishedGroup("3", 69, 0.7971, 0.11153, 0.01343, SPEED_CHANGE_SCENARIOS),
    ),
    f=0.509,
    p=0.602,
    mean_decimals=4,
    sd_decimals=5,
    se_decimals=5,
    stat_decimals=3,
    p_decimals=3,
)

# Table 9 -- Tukey HSD for Table 8.
TABLE9 = PublishedTukey(
    table="Table 9",
    anova_table="Table 8",
    rows=(
        PublishedTukeyRow("1", "2", -0.00629, 0.01819, 0.936),
        PublishedTukeyRow("1", "3", 0.01178, 0.01819, 0.794),
        PublishedTukeyRow("2", "3", 0.01807, 0.01819, 0.582),
    ),
    diff_decimals=5,
    se_decimals=5,
    p_decimals=3,
)

# Table 4 -- pre-survey demographics, counts out of 70 (study.md section 5). Category
# labels are fixed strings used by the sample-data generator; the licence category
# "none" is spelled "No license" (a CSV reader would take "None" for a missing value),
# and "4+" adults is 8: printed as 4 but
# 11.4 % of 70, and 8 makes the adults counts add up to 70.
TABLE4_COUNTS: dict[str, dict[str, int]] = {
    "gender": {"F": 41, "M": 29},
    "age_group": {"18-25": 23, "26-35": 20, "36-45": 8, "46-55": 10, "56-65": 9},
    "ethnicity": {"White": 11, "Black": 47, "Asian": 4, "Hispanic": 2, "Other": 6},
    "education": {
        "HS or less": 13,
        "College student": 7,
        "Associate": 4,
        "Bachelor": 17,
        "Graduate": 26,
        "Professional": 3,
    },
    "employment": {"Unemployed": 11, "Part time": 19, "Full time": 40},
    "license": {"No license": 2, "Learner": 6, "Class C": 59, "Class A": 3},
    "vehicle_type": {
        "Sedan": 40,
        "Midsize SUV": 11,
        "Large SUV": 5,
        "Hatchback": 2,
        "Small truck": 3,
        "Crossover large truck": 2,
        "Large truck": 6,
        "Other": 1,
    },
    "income": {"<20K": 20, "20-30K": 9, "30-50K": 10, "50-75K": 13, "75-100K": 5,
               ">100K": 13},
    "adults": {"1": 24, "2": 28, "3": 10, "4+": 8},
    "children": {"0": 49, "1": 14, "2": 4, ">2": 3},
}

PUBLISHED_TESTS = {"Table 5": TABLE5}
PUBLISHED_ANOVAS = {"Table 6": TABLE6, "Table 8": TABLE8}
PUBLISHED_TUKEY = {"Table 7": TABLE7, "Table 9": TABLE9}
