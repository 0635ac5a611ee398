"""
``benchmarks/walker-td3/claims.py`` reads Figure 7's claims and the backbone comparison by the rules of its README, on
score tables made here, where every seed of a better method lies above every seed of a worse one (P = 1, CI [1, 1])
or the seeds interleave (a CI across 0.5).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("walker_td3_claims", ROOT / "benchmarks" / "walker-td3" / "claims.py")
assert SPEC is not None and SPEC.loader is not None
claims = importlib.util.module_from_spec(SPEC)
sys.modules[SPEC.name] = claims
SPEC.loader.exec_module(claims)

LOW = [0.10, 0.12, 0.14, 0.16, 0.18]
MID = [0.30, 0.32, 0.34, 0.36, 0.38]
HIGH = [0.60, 0.62, 0.64, 0.66, 0.68]
MIXED = [0.29, 0.33, 0.35, 0.37, 0.39]  # interleaved with MID


def readings(tmp_path: Path, finals: dict[str, list[float]], walls: pd.DataFrame | None = None) -> dict[str, str]:
    rows = [
        dict(variant=variant, env="Walker2d-v5", seed=seed, final=value, auc=value, early_50=value)
        for variant, values in finals.items()
        for seed, value in enumerate(values)
    ]
    report = tmp_path / "report"
    report.mkdir()
    pd.DataFrame(rows).to_csv(report / "scores.csv", index=False)
    if walls is not None:
        walls.to_csv(report / "wall_times.csv", index=False)
    out = tmp_path / "claims.md"
    assert claims.main(["--report", str(report), "--out", str(out)]) == 0
    table = pd.read_csv(out.with_suffix(".csv"), comment="#", keep_default_na=False)
    return dict(zip(table.id, table.reading, strict=True))


SAC = dict(sac=LOW, sac_n5=MID, sac_pql=MID, sac_t4=LOW)


def test_t4_above_every_baseline(tmp_path):
    found = readings(tmp_path, dict(td3=LOW, td3_n5=MID, td3_pql=MID, td3_retrace=MID, td3_t4=HIGH, **SAC))
    assert found["strong:td3_t4"] == "supported" and found["faster:td3_t4"] == "supported"
    assert found["lags:td3_retrace"] == "supported"
    assert found["underperform:td3_pql"] == "contradicted" and found["underperform:td3_n5"] == "contradicted"
    assert found["final:td3_t4>sac_t4"] == "better" and found["final:td3>sac"] == "undecided"
    # T4 beats one-step on TD3 and ties it on SAC: undecided; beats n_steps=5 on TD3, loses to it on SAC: supported
    assert found["differs:final:td3"] == "undecided"
    assert found["differs:final:td3_n5"] == "supported"


def test_one_baseline_above_t4_contradicts_consistency(tmp_path):
    found = readings(tmp_path, dict(td3=MID, td3_n5=HIGH, td3_pql=LOW, td3_retrace=MIXED, td3_t4=MID, **SAC))
    assert found["final:td3_t4>td3_n5"] == "worse"
    assert found["strong:td3_t4"] == "contradicted"
    assert found["lags:td3_retrace"] == "undecided"
    assert found["underperform:td3_pql"] == "supported" and found["underperform:td3_n5"] == "contradicted"
    # T4 below n_steps=5 on both backbones: the same decided reading
    assert found["differs:final:td3_n5"] == "contradicted"


def test_ties_decide_nothing_and_a_missing_backbone_reads_no_comparison(tmp_path):
    found = readings(tmp_path, dict(td3=MID, td3_n5=MIXED, td3_pql=MID, td3_retrace=MIXED, td3_t4=MID))
    assert found["strong:td3_t4"] == "undecided"
    assert not any(key.startswith("differs") or "sac" in key for key in found)


def test_wall_clock_ratios_per_machine(tmp_path):
    walls = pd.DataFrame(
        [dict(machine="m", variant=v, wall_time_s=s) for v, s in (("td3", 600), ("td3", 660), ("td3_t4", 1260))]
    )
    readings(tmp_path, dict(td3=MID, td3_n5=MID, td3_pql=MID, td3_retrace=MID, td3_t4=MID), walls)
    assert "| m | td3_t4 | 1 | 21.0 | 2.00x |" in (tmp_path / "claims.md").read_text()


@pytest.mark.parametrize(
    "td3, sac, expected",
    [
        ("better", "worse", "supported"),
        ("worse", "better", "supported"),
        ("better", "better", "contradicted"),
        ("worse", "worse", "contradicted"),
        ("better", "undecided", "undecided"),
        ("undecided", "undecided", "undecided"),
    ],
)
def test_t4_fares_differently(td3, sac, expected):
    assert claims.differs(td3, sac) == expected
