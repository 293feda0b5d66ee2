"""The paired comparison that the ablation table ends with (pure numpy, no training)."""
import math

import pytest

from pipeline.runner.ablation import paired_differences, paired_markdown, student_t_two_sided_p


@pytest.mark.parametrize("t, df", [(12.706, 1), (4.303, 2), (2.776, 4), (2.228, 10), (2.042, 30)])
def test_t_test_p_matches_the_tabulated_5_percent_critical_values(t, df):
    assert student_t_two_sided_p(t, df) == pytest.approx(0.05, abs=2e-4)
    assert student_t_two_sided_p(-t, df) == student_t_two_sided_p(t, df)


def test_t_test_p_for_df_1_is_the_cauchy_closed_form():
    for t in (0.5, 1.0, 3.0):
        assert student_t_two_sided_p(t, 1) == pytest.approx(1 - 2 * math.atan(t) / math.pi, abs=1e-9)
    assert student_t_two_sided_p(0.0, 3) == 1.0


def _run(mode, seed, cm):
    return {"mode": mode, "seed": seed, "train": {}, "eval": {"median_translation_cm": cm}}


def test_paired_differences_use_only_the_seeds_both_modes_ran():
    runs = {}
    poi = [1.16, 1.43, 1.31, 1.21, 1.13]
    base = [1.39, 1.49, 1.38, 1.29, 1.28]
    for s, (a, b) in enumerate(zip(poi, base)):
        runs[f"poi_s{s}"] = _run("poi", s, a)
        runs[f"base_s{s}"] = _run("base", s, b)
    runs["por_s0"] = _run("por", 0, 1.50)
    runs["por_s7"] = _run("por", 7, 1.00)  # poi never ran seed 7: not paired
    paired = paired_differences(runs)
    assert set(paired) == {"base", "por"}
    d = [a - b for a, b in zip(poi, base)]
    mean = sum(d) / 5
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / 4)
    e = paired["base"]
    assert e["seeds"] == [0, 1, 2, 3, 4] and e["wins"] == 5
    assert e["mean_cm"] == pytest.approx(mean) and e["sd_cm"] == pytest.approx(sd)
    assert e["t"] == pytest.approx(mean / (sd / math.sqrt(5)))
    assert 0.001 < e["p_two_sided"] < 0.05
    one = paired["por"]  # a single shared seed: a difference, no test
    assert one["seeds"] == [0] and one["mean_cm"] == pytest.approx(1.16 - 1.50)
    assert "t" not in one and "p_two_sided" not in one
    md = paired_markdown(paired)
    assert "| poi - base | 5 |" in md and "5 of 5" in md and "| poi - por | 1 |" in md


def test_the_table_names_poi_on_refined_views_after_the_refiner_and_shows_small_kept_shares():
    from pipeline.runner.ablation import ablation_markdown

    row = {"seeds": 5, "t_cm_mean": 3.6, "t_cm_std": 0.3, "r_deg_mean": 1.1, "r_deg_std": 0.1,
           "recall_5cm5deg_mean": 0.57, "train_s_mean": 250.0}
    table = {"base": {**row, "poi_fraction": 0.0}, "poi": {**row, "poi_fraction": 0.00054},
             "poi_3dgs": {**row, "poi_fraction": 0.101}}
    md = ablation_markdown(table, "warp")
    assert "| warp+poi | 5 | 3.60 ± 0.30 |" in md and "| 3dgs+poi |" in md and "dif+poi" not in md
    assert "| 0.05 % |" in md and "| 10 % |" in md and "| 0 % |" in md  # 0.054 % of the cells is not "0 %"
    assert "| dif+poi |" in ablation_markdown(table, "difix")
    assert "| refined+poi |" in ablation_markdown(table, "my_backend")
    plain = ablation_markdown({"base": table["base"], "poi": table["poi"]}, "none")
    assert "| poi | 5 |" in plain  # no raw-render row: the views were not refined
