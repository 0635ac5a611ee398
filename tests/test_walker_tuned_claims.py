"""
``benchmarks/walker-tuned/claims.py`` reads the confirmation by the rules of its README, on score tables made here.

The methods' seeds are placed so that each P(X > Y) is known without the bootstrap: every seed of X above every seed
of Y gives P = 1 with the CI [1, 1] (every resample keeps them apart), and interleaved seeds give a CI across 0.5.
"""

from __future__ import annotations

import importlib.util
import io
import sys
import tarfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("walker_tuned_claims", ROOT / "benchmarks" / "walker-tuned" / "claims.py")
assert SPEC is not None and SPEC.loader is not None
claims = importlib.util.module_from_spec(SPEC)
sys.modules[SPEC.name] = claims  # (dataclasses look their module up)
SPEC.loader.exec_module(claims)

LOW = [0.10, 0.12, 0.14, 0.16, 0.18]
MID = [0.30, 0.32, 0.34, 0.36, 0.38]
HIGH = [0.60, 0.62, 0.64, 0.66, 0.68]
MIXED = [0.29, 0.33, 0.35, 0.37, 0.39]  # interleaved with MID


def write_scores(folder: Path, finals: dict[str, list[float]]) -> Path:
    rows = [
        dict(variant=variant, env="Walker2d-v5", seed=100 + seed, final=value, auc=value / 2)
        for variant, values in finals.items()
        for seed, value in enumerate(values)
    ]
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(folder / "scores.csv", index=False)
    return folder


def readings(tmp_path: Path, finals: dict[str, list[float]], *extra: str) -> dict[str, str]:
    report = write_scores(tmp_path / "report", finals)
    out = tmp_path / "claims.md"
    assert claims.main(["--report", str(report), "--out", str(out), *extra]) == 0
    table = pd.read_csv(out.with_suffix(".csv"), comment="#", keep_default_na=False)
    return dict(zip(table.id, table.reading, strict=True))


def methods(**finals: list[float]) -> dict[str, list[float]]:
    names = {"T": "sac_t4_tuned", "T0": "sac_t4", "N": "sac_tuned", "N5": "sac_n5", "P": "sac_pql_tuned", "P0": "sac_pql"}
    return {names[key]: values for key, values in finals.items()}


def test_tuned_t4_above_both_baselines_is_rescued(tmp_path):
    found = readings(tmp_path, methods(T=HIGH, T0=LOW, N=MID, N5=MID, P=MID, P0=LOW), "--tuned-n-steps", "9")
    assert found["final:sac_t4_tuned>sac_tuned"] == "better"
    assert found["rescues:final"] == "supported" and found["loses:final"] == "contradicted"
    assert found["improves_t4:final"] == "supported"
    assert found["changes_baseline:final"] == "undecided"  # N and N5 share their seeds' scores
    assert found["improves_pql:final"] == "supported" and found["t4_beats_pql:final"] == "supported"
    assert found["rescues:auc"] == "supported"  # the AUC read by the same rules


def test_tuned_t4_below_the_n_steps_baseline_loses(tmp_path):
    # above the tuned SAC, below SB3's n_steps=5: "loses" wins, whatever P(T > N) says
    found = readings(tmp_path, methods(T=MID, T0=MID, N=LOW, N5=HIGH, P=HIGH, P0=MIXED), "--tuned-n-steps", "3")
    assert found["final:sac_t4_tuned>sac_n5"] == "worse"
    assert found["rescues:final"] == "contradicted" and found["loses:final"] == "supported"
    assert found["changes_baseline:final"] == "contradicted"
    assert found["improves_t4:final"] == "undecided"
    assert found["t4_beats_pql:final"] == "contradicted"


def test_interleaved_scores_decide_nothing(tmp_path):
    found = readings(tmp_path, methods(T=MIXED, T0=MID, N=MID, N5=MID, P=MID, P0=MIXED), "--tuned-n-steps", "9")
    assert found["rescues:final"] == "undecided" and found["loses:final"] == "undecided"
    assert {found[key] for key in found if key.endswith(":final") and ">" not in key} == {"undecided"}


def test_a_best_n_steps_of_5_leaves_nothing_to_read(tmp_path):
    found = readings(tmp_path, methods(T=HIGH, T0=LOW, N=HIGH, N5=LOW), "--tuned-n-steps", "5")
    assert found["changes_baseline:final"] == "nothing to read"
    assert "final:sac_tuned>sac_n5" in found  # the pair is still reported


def test_missing_seeds_make_a_reading_interim_and_a_missing_method_no_reading(tmp_path):
    found = readings(tmp_path, methods(T=HIGH[:3], T0=LOW, N=MID, N5=MID))
    assert found["rescues:final"] == "supported"
    text = (tmp_path / "claims.md").read_text()
    assert "(interim: 3 of 5 seeds)" in text
    assert not any("pql" in key for key in found)


@pytest.mark.parametrize(
    "t_n, t_n5, expected",
    [
        ((0.6, 1.0), (0.4, 0.8), ("supported", "contradicted")),
        ((0.6, 1.0), (0.0, 0.4), ("contradicted", "supported")),
        ((0.0, 0.4), (0.6, 1.0), ("contradicted", "supported")),
        ((0.4, 0.8), (0.6, 1.0), ("undecided", "undecided")),
        ((0.5, 1.0), (0.0, 0.5), ("undecided", "undecided")),  # a bound at 0.5 is not beyond it
    ],
)
def test_the_two_rescue_rules(t_n, t_n5, expected):
    assert claims.rescue_readings(t_n, t_n5) == expected


def test_the_committed_final_scores_are_those_of_the_committed_runs():
    """
    ``scores.csv`` of the report, against the run folders in ``finished_runs.tar.gz`` read here with numpy alone: each
    run's evaluation at its last step (100k; in a resumed run's last segment), 10 episodes, its mean return and that
    return normalised by the paper's Table 4 (random 1.63, expert 4592.3).
    """
    folder = ROOT / "benchmarks" / "walker-tuned"
    found: dict[tuple[str, int], float] = {}
    with tarfile.open(folder / "finished_runs.tar.gz") as archive:
        for member in archive.getmembers():
            if not member.name.endswith("/evaluations.npz"):
                continue
            _, variant, env, seed, *_ = member.name.split("/")
            assert env == "Walker2d-v5"
            extracted = archive.extractfile(member)
            assert extracted is not None
            with np.load(io.BytesIO(extracted.read())) as evaluations:
                at_end = evaluations["timesteps"] == 100_000
                if at_end.any():
                    returns = evaluations["results"][at_end][-1]
                    assert returns.shape == (10,)
                    key = (variant, int(seed.removeprefix("seed_")))
                    assert key not in found, f"{key}: two segments end at 100k steps"
                    found[key] = float(returns.mean())
    scores = pd.read_csv(folder / "scores.csv", comment="#")
    tuned = scores[scores.variant.isin(["sac_t4_tuned", "sac_tuned", "sac_pql_tuned"])]
    assert set(found) == {(row.variant, row.seed) for row in tuned.itertuples()}
    assert len(found) == 15
    for row in tuned.itertuples():
        raw = found[(row.variant, row.seed)]
        assert row.final_return == pytest.approx(raw, rel=1e-6)
        assert row.final == pytest.approx((raw - 1.63) / (4592.3 - 1.63), rel=1e-6)
