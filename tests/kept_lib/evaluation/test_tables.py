"""The evaluate tables: the paper-style ablation table."""

import numpy as np
import pandas as pd
import pytest

from kept_lib.evaluation.tables import build_ablation_table


def test_build_ablation_table():
    def summ(l2, col):
        return {"metrics": {"uniad_noavg": {"KEPT": {"L2_1s": l2, "L2_2s": l2, "L2_3s": l2, "L2_avg": l2,
                                                      "Col_1s": col, "Col_2s": col, "Col_3s": col, "Col_avg": col}}}}

    runs = [{"labels": {"Top-K": k}, "summary": summ(0.7 + 0.01 * k, 0.2)} for k in range(3)]
    runs.append({"labels": {"Top-K": 3}, "table": pd.DataFrame([{"method": "KEPT", "protocol": "uniad_noavg",
                                                                  "L2_1s": 1.0, "L2_avg": 1.0}]),
                 "extra": {"Avg. Inf. Time (s)": 7.36}})
    df = build_ablation_table(runs)
    assert list(df["Top-K"]) == [0, 1, 2, 3]
    assert df.loc[2, "L2_avg"] == pytest.approx(0.72) and np.isnan(df.loc[3, "Col_avg"])
    assert df.loc[3, "Avg. Inf. Time (s)"] == 7.36
    with pytest.raises(ValueError, match="runs\\[0\\]"):
        build_ablation_table([{"labels": {"a": 1}, "summary": {"metrics": {}}}])
