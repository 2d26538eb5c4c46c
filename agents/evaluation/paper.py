"""The paper's settings and reported numbers (RFusion, SenSys 2021), in one place: the
evaluation runs its settings, and every report and JSON puts its numbers beside ours.

Settings: `STOPPING_CRITERIA` (§8.2), `TAG_ORIENTATIONS_DEG` (Table 1), `FIG10_ERRORS` (§8.3).
Numbers: `SEARCH` (§9.1, §9.2, §9.4) and `RETRIEVAL` (§8.3, §9.3, §9.5).
"""

STOPPING_CRITERIA = ((0.01, 3), (0.04, 3), (0.06, 3), (0.01, 2), (0.04, 2), (0.06, 2))  # §8.2
TAG_ORIENTATIONS_DEG = (0, 30, 60, 90, 120, 150)  # Table 1 (§9.4)
FIG10_ERRORS = (0.01, 0.02, 0.04, 0.08)  # §8.3: injected localization errors (m)

# The search results (§9.1, §9.2, §9.4), metres; None where the paper reports a failure.
SEARCH = {
    "fig8": {"median_error_m": {3: 0.010, 13: 0.0043}, "p90_error_m": {3: 0.035, 6: 0.020}},
    "fig11": {"median_error_xyz_m": (0.001, 0.0026, 0.006),
              "p90_error_xyz_m": (0.0307, 0.0285, 0.0216)},
    "fig12": {"rfusion": {"median_travel_m": 1.18, "p90_travel_m": 1.8},
              "array": {"median_travel_m": 2.31, "p90_travel_m": 2.45}},
    "errors": {"rfusion": 0.0118, "array": 0.0102},  # §9.2a
    "fig13": {"median_travel_m": {"rfusion": 1.18, "no_rl_vision": 1.63, "rl_no_vision": 1.76},
              "median_error_m": {"rfusion": 0.011, "rl_no_vision": 0.0075},
              "p90_error_m": {"no_rl_vision": 0.2622}},
    "fig9": {"travel_ratio_1cm_over_4cm_2x": 1.20},
    "table1": {"rfusion": (0.0109, 0.0135, 0.0162, 0.0141, 0.0272, 0.026),
               "no_rotation": (0.0181, 0.0041, None, None, None, 0.011)},
}

# The paper's numbers, beside ours in every JSON: Fig. 10 mean efficiencies (§8.3), Fig. 14
# median picks where the text states them (§9.3), Table 2 successes of 10 trials (§9.5), and
# the median picks of vision-only mechanical search on piles like these ([5], §9.3).
RETRIEVAL = {"fig10_mean_efficiency": {"1": 0.67, "2": 0.63, "4": 0.56, "8": 0.46},
             "fig14_median_picks": {"los_scattered": 1.0, "los_one_pile": 1.5, "nlos_one_pile": 3.0,
                                    "nlos_two_piles": 2.0, "nlos_big_small_pile": None},
             "table2_successes_of_10": {"los_scattered": 10, "los_one_pile": 10,
                                        "nlos_one_pile": 9, "nlos_two_piles": 9,
                                        "nlos_big_small_pile": 10},
             "vision_only_median_picks": 6.5}
