"""Mean and spread over world seeds (evaluation/seeds.py), worked out by hand."""

import pytest

from evaluation.seeds import seed_summary


def test_seed_summary_by_hand() -> None:
    per = {
        0: {"ours_instance_f": 0.5, "ours_instance_f_ci95": [0.4, 0.6], "gp_precision": None, "n": 10},
        1: {"ours_instance_f": 0.7, "ours_instance_f_ci95": [0.6, 0.8], "gp_precision": None, "n": 20},
        2: {"ours_instance_f": 0.6, "ours_instance_f_ci95": [0.5, 0.7], "gp_precision": None, "n": 30},
    }
    res = seed_summary(per)
    assert res["seeds"] == [0, 1, 2]
    assert res["mean"]["ours_instance_f"] == pytest.approx(0.6)
    assert res["std"]["ours_instance_f"] == pytest.approx(0.1)  # sample std of 0.5, 0.7, 0.6
    assert res["min"]["n"] == 10 and res["max"]["n"] == 30
    # intervals and unmeasured figures are not averaged
    assert "ours_instance_f_ci95" not in res["mean"] and "gp_precision" not in res["mean"]
    assert res["per_seed"]["1"] == per[1]


def test_one_seed_has_no_spread_and_prints() -> None:
    from evaluation.seeds import print_seed_table

    res = seed_summary({3: {"instance_f": 0.4, "test_objects": 12}})
    assert res["std"]["instance_f"] is None and res["mean"]["test_objects"] == 12
    print_seed_table(res)  # a single seed prints "-" for its spread
