"""
Experiments: the analysis on small synthetic logs (hand-checkable normalisation, AUC, IQM, CIs, probability of
improvement, the cap-length ablation and the truncation-length curves), and the runner end to end at a tiny budget
(two variants x Pendulum-v1 x one seed, 300 steps) including a resume that skips the finished runs and an
interrupted run that restarts cleanly.

Needs rliable (its ``metrics``), matplotlib, pandas and tensorboard (the ``plots`` and ``zoo`` extras).
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th
import yaml
from conftest import wait_until

from sb3_t4.experiments import analysis, presets, references
from sb3_t4.experiments.__main__ import main as experiments_main
from sb3_t4.experiments.archive import pack
from sb3_t4.experiments.errors import InputError
from sb3_t4.experiments.runner import DONE, RunSpec, baseline_config, plan, single_thread_env
from sb3_t4.operators import OPERATORS, TraceOperator, Traces, later_valid, make_operator, register_operator

HOPPER = references.REFERENCES["Hopper"]
WALKER = references.REFERENCES["Walker2d"]
STEPS = np.array([1000, 2000, 3000, 4000])
RAMP = np.array([0.25, 0.5, 0.75, 1.0])  # normalised curve = final * RAMP


def returns_of(normalised: np.ndarray, reference: references.Reference) -> np.ndarray:
    return reference.random + np.asarray(normalised) * (reference.expert - reference.random)


def fake_run(
    root: Path,
    variant: str,
    algo: str,
    env: str,
    seed: int,
    returns: np.ndarray,
    config: dict | None = None,
    scalars: dict[str, list[tuple[int, float]]] | None = None,
    preset: str = "synthetic",
    label: str | None = None,
    episode_seconds: float | None = None,
    wall_time_s: float | None = None,
    hardware: str | None = None,
) -> Path:
    """A run folder as the runner leaves it: done.json, the zoo's evaluations.npz and config.yml, optional TensorBoard."""
    folder = root / preset / variant / env / f"seed_{seed}"
    zoo = folder / "zoo" / algo / f"{env}_1"
    (zoo / env).mkdir(parents=True)
    results = np.repeat(np.asarray(returns, dtype=float)[:, None], 2, axis=1)  # 2 identical episodes per evaluation
    np.savez(zoo / "evaluations.npz", timesteps=STEPS, results=results, ep_lengths=np.full_like(results, 1000))
    with open(zoo / env / "config.yml", "w") as file:
        yaml.safe_dump(config or {}, file)
    record = {
        "preset": preset,
        "variant": variant,
        "label": label or variant,
        "algo": algo,
        "env": env,
        "seed": seed,
        "steps": int(STEPS[-1]),
        "eval_freq": 1000,
        "eval_episodes": 2,
        "params": {},
    }
    if wall_time_s is not None:
        record["wall_time_s"] = wall_time_s
    if hardware is not None:
        record.update(hardware=hardware, versions={"sb3_t4": "0.1.0"})
    (folder / DONE).write_text(json.dumps(record))
    if episode_seconds is not None:  # the training Monitor: episodes of 500 steps, each taking episode_seconds
        lines = ["#" + json.dumps({"t_start": 0.0, "env_id": env}), "r,l,t"]
        lines += [f"1.0,500,{episode_seconds * (i + 1)}" for i in range(int(STEPS[-1]) // 500)]
        (zoo / "0.monitor.csv").write_text("\n".join(lines) + "\n")
    if scalars:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(folder / "tb" / env / "SACMultiStep_1"))
        for tag, points in scalars.items():
            for step, value in points:
                writer.add_scalar(tag, value, step)
        writer.close()
    return folder


# ---------------------------------------------------------------------------------- scores of one run


def test_normalisation_uses_table_4():
    assert references.reference_for("Hopper-v5") == HOPPER
    assert (HOPPER.random, HOPPER.expert) == (-20.27, 3234.3)
    assert references.reference_for("Humanoid-v5").expert == 9024.95  # Table 4's (Minari) Humanoid row
    np.testing.assert_allclose(references.normalise([-20.27, 3234.3, (3234.3 - 20.27) / 2], -20.27, 3234.3), [0, 1, 0.5])
    assert references.reference_for("Pendulum-v1").random is None  # measured
    assert references.reference_for("CartPole-v1") is None


def test_measured_random_reference_is_reproducible():
    first = references.measure_random("Pendulum-v1", episodes=3, seed=0)
    assert first == references.measure_random("Pendulum-v1", episodes=3, seed=0)
    assert -2000 < first[0] < -500  # a uniform-random pendulum never swings up


def test_auc_and_early_budgets_by_hand():
    scores = np.array([0.0, 1 / 3, 2 / 3, 1.0])
    assert analysis.auc(STEPS, scores) == pytest.approx(0.5)
    assert analysis.auc(STEPS, 0.8 * RAMP) == pytest.approx(0.8 * 0.625)
    assert analysis.early_score(STEPS, scores, 2500) == pytest.approx(1 / 3)  # the last evaluation at or before 2500
    assert analysis.early_score(STEPS, scores, 500) == 0.0  # before the first: the first
    assert analysis.early_budget(4000, STEPS, 0.25) == 1000 and analysis.early_budget(6000, STEPS, 0.5) == 3000


# ---------------------------------------------------------------------------------- aggregates


A_HOPPER, A_WALKER = [0.0, 0.1, 0.2, 1.0], [0.3, 0.4, 0.5, 2.0]  # finals of variant "a" (normalised)
B_HOPPER, B_WALKER = 0.5, 0.7  # variant "b": the same final on every seed


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    t4 = {"operator": "t4", "cap_length": 5}
    for seed in range(4):
        for env, reference, a, b in (("Hopper-v5", HOPPER, A_HOPPER, B_HOPPER), ("Walker2d-v5", WALKER, A_WALKER, B_WALKER)):
            fake_run(root, "a", "sac", env, seed, returns_of(a[seed] * RAMP, reference))
            scalars = {
                "train/trace_length": [(500, 4.0), (900, 2.0), (1500, 3.0 + seed), (2500, 2.0), (3500, 1.0)],
                "train/trace_coef": [(500, 0.5), (1500, 0.4), (2500, 0.3), (3500, 0.2)],
                "train/disagreement": [(500, 0.9), (3500, 0.5)],
            }
            fake_run(root, "b", "sac_t4", env, seed, returns_of(b * RAMP, reference), config=t4, scalars=scalars)
    # the cap ablation, on Hopper only: t4 and pql at K = 3 and 10 (final = K / 10 for t4, K / 20 for pql)
    for operator, divisor in (("t4", 10), ("pql", 20)):
        for cap in (3, 10):
            for seed in range(2):
                fake_run(
                    root,
                    f"sac_{operator}_cap{cap}",
                    f"sac_{operator}",
                    "Hopper-v5",
                    seed,
                    returns_of(cap / divisor * RAMP, HOPPER),
                    config={"operator": operator, "cap_length": cap},
                    preset="ablation",
                )
    out = tmp_path_factory.mktemp("report")
    result = analysis.analyze(root, out, preset=None, reps=300, command="pytest synthetic")
    return root, out, result


def test_iqm_median_mean_and_optimality_gap_by_hand():
    a = np.array([A_HOPPER, A_WALKER]).T  # [4 runs, 2 tasks]
    b = np.array([[B_HOPPER, B_WALKER]] * 4)
    stats = analysis.aggregate_scores({"a": a, "b": b}, reps=500)
    # a: sorted 0, .1, .2, .3, .4, .5, 1, 2 -> IQM = mean(.2, .3, .4, .5); median of the pooled scores (.3 + .4) / 2;
    # mean 4.5 / 8; gap = mean(max(1 - x, 0))
    assert stats["a"]["IQM"][0] == pytest.approx(0.35)
    assert stats["a"]["Median"][0] == pytest.approx(0.35)
    assert stats["a"]["Mean"][0] == pytest.approx(0.5625)
    assert stats["a"]["Optimality gap"][0] == pytest.approx(4.5 / 8)
    for name, (point, low, high) in stats["a"].items():
        assert low <= point <= high, name
        assert 0.0 <= low and high <= 2.0 and high > low, name  # within the data's range, not degenerate
    # b: every run of a task identical -> every bootstrap replicate is the data -> a point CI
    assert stats["b"]["IQM"] == pytest.approx((0.6, 0.6, 0.6))
    assert stats["b"]["Optimality gap"] == pytest.approx((0.4, 0.4, 0.4))


def test_stratified_bootstrap_resamples_within_tasks():
    # task 0 holds 0s and task 1 holds 1s: a resample never mixes them, so the mean of task 1's column is always 1
    scores = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
    point, low, high = analysis.stratified_bootstrap_ci(lambda x: x[:, 1].mean(), scores, reps=200)
    assert point == low == high == 1.0
    # one run per task: the CI is the point
    assert analysis.stratified_bootstrap_ci(np.mean, np.array([[0.2, 0.9]]), reps=50) == pytest.approx((0.55, 0.55, 0.55))


def test_probability_of_improvement_by_hand():
    a = np.array([A_HOPPER, A_WALKER]).T
    b = np.array([[B_HOPPER, B_WALKER]] * 4)
    found = analysis.probability_of_improvement({"b > a": (b, a), "b > b": (b, b)}, reps=300)
    point, low, high = found["b > a"]
    assert point == pytest.approx(0.75)  # b beats 3 of a's 4 runs on each task
    assert 0.0 <= low <= point <= high <= 1.0
    assert found["b > b"] == pytest.approx((0.5, 0.5, 0.5))  # ties count 1/2


def test_report_on_synthetic_logs(synthetic):
    _, out, result = synthetic
    assert result["runs"] == 16 + 8
    assert result["aggregates"]["final"]["a"]["IQM"][0] == pytest.approx(0.35)
    assert result["aggregates"]["auc"]["b"]["IQM"][0] == pytest.approx(0.6 * 0.625)
    assert result["aggregates"]["early_25"]["b"]["Mean"][0] == pytest.approx(0.6 * 0.25)
    assert result["poi"]["final: b > a"][0] == pytest.approx(0.75)
    for name in (
        "report.md",
        "learning_curves.png",
        "aggregates.png",
        "iqm_curve.png",
        "probability_of_improvement.png",
        "trace_length.png",
        "cap_ablation.png",
        "cap_ablation_curves.png",
    ):
        assert (out / name).is_file(), name
    for table in out.glob("*.csv"):
        assert table.read_text().startswith("# command: pytest synthetic\n# versions: "), table.name
    scores = pd.read_csv(out / "scores.csv", comment="#")
    row = scores[(scores.variant == "a") & (scores.env == "Walker2d-v5") & (scores.seed == 3)].iloc[0]
    assert row["final"] == pytest.approx(2.0) and row["auc"] == pytest.approx(2.0 * 0.625)
    assert row["final_return"] == pytest.approx(returns_of(2.0, WALKER))
    curves = pd.read_csv(out / "learning_curves.csv", comment="#")
    last = curves[(curves.variant == "b") & (curves.env == "Hopper-v5") & (curves.timestep == 4000)].iloc[0]
    assert last["mean"] == last["ci_low"] == last["ci_high"] == pytest.approx(returns_of(0.5, HOPPER))
    report = (out / "report.md").read_text()
    assert "-v2" in report and "Minari" in report and "command: pytest synthetic" in report


def test_published_scores_are_reference_lines_on_the_step_curves_only(tmp_path, monkeypatch):
    """Walker2d has RL Zoo's published SAC and TQC scores: a table, a CSV and dashed lines on the curves against
    steps (none against wall-clock time, none on Hopper, which has no published score in the table)."""
    root = tmp_path / "logs"
    for seed in range(2):
        for env, reference in (("Hopper-v5", HOPPER), ("Walker2d-v5", WALKER)):
            fake_run(root, "a", "sac", env, seed, returns_of(0.5 * RAMP, reference), episode_seconds=10.0)
    drawn: dict[str, dict[str, list[tuple[str, float]]]] = {}
    save = analysis.context.Writer.png

    def record(writer, figure, name):
        drawn[name] = {
            ax.get_title(): [(line.get_label(), line.get_ydata()[0]) for line in ax.get_lines() if line.get_linestyle() != "-"]
            for ax in figure.axes
        }
        save(writer, figure, name)

    monkeypatch.setattr(analysis.context.Writer, "png", record)
    out = tmp_path / "out"
    result = analysis.analyze(root, out, reps=50, command="published")
    walker = references.published_for("Walker2d-v5")
    assert [score.algo for score in walker] == ["sac", "tqc"] and references.published_for("Hopper-v5") == ()
    expected = [(score.label, score.mean) for score in walker]
    assert all("Walker2d-v3" in label and "1M steps" in label for label, _ in expected)
    assert drawn["learning_curves.png"] == {"Hopper-v5": [], "Walker2d-v5": expected}
    assert all(lines == [] for lines in drawn["learning_curves_wall.png"].values())
    table = pd.read_csv(out / "published_scores.csv", comment="#")
    assert list(table.env) == ["Walker2d-v5", "Walker2d-v5"] and list(table["mean"]) == [3863.203, 4380.72]
    assert [row["algo"] for row in result["published"]] == ["sac", "tqc"]
    report = (out / "report.md").read_text()
    assert "## Published scores (reference lines)" in report
    assert "| Walker2d-v5 | tqc | Walker2d-v3 | 4380.72 | 500.49 | 1,000,000 |" in report


def test_truncation_length_curve_on_synthetic_logs(synthetic):
    _, out, _ = synthetic
    trace = pd.read_csv(out / "trace_length.csv", comment="#")
    length = trace[(trace.variant == "b") & (trace.env == "Hopper-v5") & (trace.tag == "train/trace_length")]
    # bins of eval_freq = 1000 steps: (0, 1000] holds 4 and 2 -> 3; (1000, 2000] holds 3 + seed -> mean over seeds 4.5
    assert list(length.step_bin_end) == [1000, 2000, 3000, 4000][: len(length)]
    assert length["mean"].iloc[0] == pytest.approx(3.0) and length["mean"].iloc[1] == pytest.approx(4.5)
    assert length["ci_low"].iloc[1] < 4.5 < length["ci_high"].iloc[1]
    assert length["mean"].iloc[-1] == pytest.approx(1.0)
    p = trace[(trace.variant == "b") & (trace.tag == "train/disagreement") & (trace.env == "Hopper-v5")]
    assert p["mean"].iloc[0] == pytest.approx(0.9) and p["mean"].iloc[-1] == pytest.approx(0.5)


def test_cap_ablation_on_synthetic_logs(synthetic):
    _, out, result = synthetic
    rows = {(row["operator"], row["cap_length"]): row for row in result["ablation"]}
    assert set(rows) == {("t4", 3), ("t4", 5), ("t4", 10), ("pql", 3), ("pql", 10)}  # b (t4, K=5) joins the t4 line
    assert rows[("t4", 10)]["final"] == pytest.approx(1.0) and rows[("pql", 3)]["final"] == pytest.approx(0.15)
    assert rows[("t4", 3)]["auc"] == pytest.approx(0.3 * 0.625) and rows[("t4", 3)]["n_seeds"] == 2
    assert rows[("t4", 5)]["n_seeds"] == 4
    table = pd.read_csv(out / "cap_ablation.csv", comment="#")
    assert len(table) == 5 and set(table.env) == {"Hopper-v5"}


class HalfTrace(TraceOperator):
    """A Retrace-family operator with an option of its own: ``c_j = scale * lambda`` (registered by its fixture)."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken"})

    def __init__(self, gamma: float, lambda_: float = 1.0, scale: float = 0.5) -> None:
        super().__init__(gamma, lambda_)
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f"scale must be in [0, 1], got {scale}")
        self.scale = float(scale)

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        return Traces(later_valid(mask).to(th.float32) * self.scale * self.lambda_)


@pytest.fixture
def half_trace():
    register_operator("half_trace")(HalfTrace)
    yield HalfTrace
    del OPERATORS["half_trace"]


def test_the_analysis_groups_and_prints_by_the_options_an_operator_declares(half_trace, tmp_path):
    """Runs that differ only in an option of a newly registered operator are two targets, never one group."""
    assert repr(half_trace(0.9, 0.7, scale=0.25)) == "HalfTrace(gamma=0.9, lambda_=0.7, scale=0.25)"
    assert repr(make_operator("t4", 0.99, 0.7, disagreement="coupling")) == (
        "T4(gamma=0.99, lambda_=0.7, disagreement='coupling')"
    )
    root = tmp_path / "logs"
    for scale, level in ((0.5, 0.2), (0.25, 0.6)):  # 0.5 is the default: given for K = 3, left out for K = 10
        for cap in (3, 10):
            options = {"scale": scale} if (scale, cap) != (0.5, 10) else {}
            config = {"operator": "half_trace", "cap_length": cap, "operator_kwargs": options}
            for seed in range(2):
                returns = returns_of((level + cap / 100) * RAMP, HOPPER)
                fake_run(root, f"sac_half_{scale}_k{cap}", "sac_half_trace", "Hopper-v5", seed, returns, config=config)
    result = analysis.analyze(root, tmp_path / "out", reps=50, command="options")
    rows = {(row["operator"], row["cap_length"]): row for row in result["ablation"]}
    # the default scale given or not is one target; the other scale is another, each with its own K = 3 and K = 10
    assert set(rows) == {("half_trace", 3), ("half_trace", 10), ("half_trace[scale=0.25]", 3), ("half_trace[scale=0.25]", 10)}
    assert rows[("half_trace", 10)]["final"] == pytest.approx(0.3) and rows[("half_trace", 3)]["n_seeds"] == 2
    assert rows[("half_trace[scale=0.25]", 3)]["final"] == pytest.approx(0.63)
    runs = analysis.load_runs(root)
    by_variant = {run.variant: run for run in runs}
    assert by_variant["sac_half_0.5_k10"].options == by_variant["sac_half_0.5_k3"].options == {"scale": 0.5}
    assert by_variant["sac_half_0.25_k3"].changed_options == {"scale": 0.25}
    # the report's critic-target column names the changed option
    report = (tmp_path / "out" / "report.md").read_text()
    assert "`half_trace[scale=0.25]` K=3" in report and "`half_trace` K=10" in report


def test_wall_clock_curves_wall_times_and_an_ablation_across_presets(tmp_path):
    """Hand-checkable numbers of the tables added for the Hopper report, on a log set of three presets."""
    root = tmp_path / "logs"
    for seed, seconds in ((0, 10.0), (1, 20.0)):
        t4 = {"operator": "t4", "cap_length": 5, "disagreement": "paper"}
        fake_run(
            root,
            "sac_t4",
            "sac_t4",
            "Hopper-v5",
            seed,
            returns_of(0.5 * RAMP, HOPPER),
            config=t4,
            preset="hopper",
            episode_seconds=seconds,
            wall_time_s=8 * seconds + 5,
        )
        for cap, preset in ((5, "hopper"), (3, "hopper-ablation")):
            fake_run(
                root,
                f"sac_n{cap}",
                "sac",
                "Hopper-v5",
                seed,
                returns_of(cap / 10 * RAMP, HOPPER),
                config={"n_steps": cap},
                preset=preset,
                episode_seconds=seconds,
                wall_time_s=100.0,
            )
        fake_run(root, "sac_n7", "sac", "Hopper-v5", seed, returns_of(RAMP, HOPPER), config={"n_steps": 7}, preset="other")
    out = tmp_path / "out"
    result = analysis.analyze(root, out, preset=("hopper", "hopper-ablation"), reps=200, command="pytest presets")
    assert result["runs"] == 6  # the "other" preset is left out
    # wall clock: 500-step episodes of 10 s and 20 s -> evaluation at 4000 steps after 80 s and 160 s: 2 minutes on average
    wall = pd.read_csv(out / "learning_curves_wall.csv", comment="#")
    last = wall[(wall.variant == "sac_t4")].iloc[-1]
    assert last["wall_minutes"] == pytest.approx(2.0) and last["mean"] == pytest.approx(returns_of(0.5, HOPPER))
    assert wall[wall.variant == "sac_t4"].iloc[0]["wall_minutes"] == pytest.approx((20 + 40) / 2 / 60)
    assert (out / "learning_curves_wall.png").is_file()
    # every run's wall time and speed
    walls = pd.read_csv(out / "wall_times.csv", comment="#")
    row = walls[(walls.variant == "sac_t4") & (walls.seed == 1)].iloc[0]
    assert row["wall_time_s"] == 165 and row["steps_per_s"] == pytest.approx(4000 / 165)
    # the probability of improvement at half the budget: T4 (0.25 at 2000 steps) against n_steps=5 (0.25) and 3 (0.15)
    poi = result["poi"]
    assert poi["early_50: sac_t4 > sac_n3"][0] == pytest.approx(1.0) and poi["early_50: sac_t4 > sac_n5"][0] == 0.5
    # SB3's n_steps=K is ablated across the two presets: K=3 from hopper-ablation, K=5 from hopper
    rows = {(r["operator"], r["cap_length"]): r for r in result["ablation"]}
    assert set(rows) == {("sb3_nstep", 3), ("sb3_nstep", 5)}
    assert rows[("sb3_nstep", 3)]["final"] == pytest.approx(0.3) and rows[("sb3_nstep", 5)]["early_50"] == pytest.approx(0.25)
    assert rows[("sb3_nstep", 5)]["steps"] == 4000


def test_wall_times_of_runs_on_several_machines_are_tabled_per_machine(tmp_path):
    """Runs of one variant on two machines (as done.json records them): one table row per machine, never pooled."""
    root = tmp_path / "logs"
    for seed, hardware, wall in ((0, "Xeon, 2 CPU(s)", 100.0), (1, "Xeon, 2 CPU(s)", 120.0), (2, "EPYC, 2 CPU(s)", 300.0)):
        for variant, factor in (("sac", 1.0), ("sac_t4", 1.5)):
            returns = returns_of(0.5 * RAMP, HOPPER)
            fake_run(root, variant, variant, "Hopper-v5", seed, returns, wall_time_s=factor * wall, hardware=hardware)
    out = tmp_path / "out"
    result = analysis.analyze(root, out, reps=50, command="machines")
    machines = {row["machine"] for row in result["wall_times"]}
    assert machines == {"Xeon, 2 CPU(s); sb3_t4 0.1.0", "EPYC, 2 CPU(s); sb3_t4 0.1.0"}
    report = (out / "report.md").read_text()
    assert "These runs ran on 2 machines" in report
    assert "- M1: Xeon, 2 CPU(s); sb3_t4 0.1.0" in report and "- M2: EPYC, 2 CPU(s); sb3_t4 0.1.0" in report
    assert "| sac | Hopper-v5 | M1 | 2 | 1.8 | 100, 120 |" in report
    assert "| sac | Hopper-v5 | M2 | 1 | 5.0 | 300 |" in report
    assert "| sac_t4 | Hopper-v5 | M2 | 1 | 7.5 | 450 |" in report
    walls = pd.read_csv(out / "wall_times.csv", comment="#")
    xeon, epyc = "Xeon, 2 CPU(s); sb3_t4 0.1.0", "EPYC, 2 CPU(s); sb3_t4 0.1.0"
    assert list(walls[walls.variant == "sac"].sort_values("seed").machine) == [xeon, xeon, epyc]


def short_ablation_run(root: Path, seed: int) -> None:
    """SB3's n_steps=3 (final 0.3) in a preset of its own, 3000 steps long: its evaluations stop there."""
    run = fake_run(
        root, "sac_n3", "sac", "Hopper-v5", seed, returns_of(0.3 * RAMP, HOPPER), config={"n_steps": 3}, preset="abl"
    )
    npz = next(run.glob("zoo/*/*/evaluations.npz"))
    data = dict(np.load(npz))
    np.savez(npz, timesteps=STEPS[:3], results=data["results"][:3], ep_lengths=data["ep_lengths"][:3])
    record = json.loads((run / DONE).read_text())
    (run / DONE).write_text(json.dumps(dict(record, steps=3000)))


def test_cap_ablation_reads_every_k_at_the_shortest_budget(tmp_path):
    root = tmp_path / "logs"
    for seed in range(2):
        fake_run(
            root, "sac_n5", "sac", "Hopper-v5", seed, returns_of(0.5 * RAMP, HOPPER), config={"n_steps": 5}, preset="hopper"
        )
        short_ablation_run(root, seed)
    result = analysis.analyze(root, tmp_path / "out", reps=100, command="budgets")
    rows = {r["cap_length"]: r for r in result["ablation"]}
    # K=5 read at 3000 steps: 0.5 * 0.75; its full-budget final (0.5) stays in the main tables
    assert rows[5]["final"] == pytest.approx(0.375) and rows[3]["final"] == pytest.approx(0.225)
    assert rows[5]["steps"] == rows[3]["steps"] == 3000
    assert result["scores"][("sac_n5", "Hopper-v5", 0)]["final"] == pytest.approx(0.5)


def test_score_comparisons_leave_out_the_variants_run_at_a_shorter_budget(tmp_path):
    """A cap ablation at a shorter budget beside its main runs: its finals are not compared with the main finals."""
    root = tmp_path / "logs"
    t4 = {"operator": "t4", "cap_length": 5, "disagreement": "paper"}
    for seed in range(2):
        fake_run(root, "sac_t4", "sac_t4", "Hopper-v5", seed, returns_of(0.4 * RAMP, HOPPER), config=t4, preset="hopper")
        fake_run(
            root, "sac_n5", "sac", "Hopper-v5", seed, returns_of(0.5 * RAMP, HOPPER), config={"n_steps": 5}, preset="hopper"
        )
        short_ablation_run(root, seed)
    out = tmp_path / "out"
    result = analysis.analyze(root, out, reps=100, command="budgets")
    # the aggregates and the probability of improvement compare the 4000-step variants only
    assert set(result["aggregates"]["final"]) == {"sac_t4", "sac_n5"}
    assert result["aggregates"]["final"]["sac_n5"]["IQM"][0] == pytest.approx(0.5)
    assert set(result["poi"]) == {f"{score}: sac_t4 > sac_n5" for score in ("final", "auc", "early_50")}
    assert result["poi"]["final: sac_t4 > sac_n5"][0] == 0.0  # 0.4 against 0.5 on every seed
    curves = pd.read_csv(out / "learning_curves.csv", comment="#")
    assert set(curves.variant) == {"sac_t4", "sac_n5"}
    # the shorter variant stays in the ablation (every K at 3000 steps), the run list and the wall times
    assert {r["cap_length"]: r["final"] for r in result["ablation"]} == pytest.approx({3: 0.225, 5: 0.375})
    assert set(pd.read_csv(out / "wall_times.csv", comment="#").variant) == {"sac_t4", "sac_n5", "sac_n3"}
    report = (out / "report.md").read_text()
    assert "`sac_n3` ran at a shorter budget" in report and "| Hopper-v5 | 3000 |" in report


def test_analysis_accepts_a_subset(tmp_path):
    """Unequal seeds per env: a variant's aggregate uses the seeds it finished on every env."""
    for seed in range(3):
        fake_run(tmp_path, "a", "sac", "Hopper-v5", seed, returns_of([0.1, 0.2, 0.3, 0.4], HOPPER))
    fake_run(tmp_path, "a", "sac", "Walker2d-v5", 1, returns_of([0.1, 0.2, 0.3, 0.9], WALKER))
    (tmp_path / "synthetic" / "a" / "Walker2d-v5" / "seed_7").mkdir(parents=True)  # unfinished: no done.json
    result = analysis.analyze(tmp_path, tmp_path / "out", reps=100, command="subset")
    assert result["runs"] == 4
    assert result["aggregates"]["final"]["a"]["Mean"][0] == pytest.approx((0.4 + 0.9) / 2)  # seed 1 only
    empty = analysis.analyze(tmp_path / "nothing", tmp_path / "empty", command="none")
    assert empty["runs"] == 0 and "No finished runs" in (tmp_path / "empty" / "report.md").read_text()


def test_several_log_dirs_are_analysed_as_their_union(tmp_path, capsys):
    """Parts of one preset run by two installs, each in its own log dir: one report, as if they were in one folder. A
    run found in both would count as two seeds, so it is an error (a one-line error from the command line)."""
    union, first, second = tmp_path / "union", tmp_path / "first", tmp_path / "second"
    for seed in range(3):
        for variant, final, part in (("a", 0.2 + 0.1 * seed, first), ("b", 0.4, second)):
            returns = returns_of(final * RAMP, HOPPER)
            fake_run(union, variant, "sac", "Hopper-v5", seed, returns)
            fake_run(part, variant, "sac", "Hopper-v5", seed, returns)
    whole = analysis.analyze(union, tmp_path / "whole", reps=100, command="union")
    split = analysis.analyze([first, second], tmp_path / "split", reps=100, command="split")
    assert split["runs"] == whole["runs"] == 6
    assert split["aggregates"] == whole["aggregates"] and split["poi"] == whole["poi"]
    assert split["aggregates"]["final"]["a"]["Mean"][0] == pytest.approx(0.3)  # seeds 0-2 from the first folder
    assert split["aggregates"]["final"]["b"]["Mean"][0] == pytest.approx(0.4)  # and from the second
    report = (tmp_path / "split" / "report.md").read_text()
    assert f"Finished runs found under `{first}` and `{second}`: **6**" in report
    assert len(analysis.load_runs([first, first / "synthetic"])) == 3  # a folder reached twice is read once

    cli_out = tmp_path / "cli"
    argv = ["analyze", "--log-dir", str(first), str(second), "--out", str(cli_out), "--reps", "100"]
    assert experiments_main(argv) == 0
    assert f"Finished runs found under `{first}` and `{second}`: **6**" in (cli_out / "report.md").read_text()

    fake_run(second, "a", "sac", "Hopper-v5", 1, returns_of(0.3 * RAMP, HOPPER))  # seed 1 of "a" in both
    with pytest.raises(analysis.DuplicateRunError, match="run synthetic/a/Hopper-v5/1 is in two folders"):
        analysis.load_runs([first, second])
    capsys.readouterr()
    assert experiments_main([*argv[:-4], "--out", str(tmp_path / "refused"), "--reps", "100"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("python -m sb3_t4.experiments analyze: error: run synthetic/a/Hopper-v5/1 is in two folders")
    assert error.count("\n") == 1
    assert not (tmp_path / "refused" / "report.md").exists()


def test_a_run_made_of_segments_is_read_as_one(tmp_path):
    """
    A run that went on from checkpoints (``segments`` in done.json): each listed segment gives its evaluations and
    scalars after its start and up to the next one's, and its wall-clock times after the run's compute time before it;
    a segment that stopped after the last checkpoint (``Hopper-v5_2`` here, not listed) is left out.
    """
    from torch.utils.tensorboard import SummaryWriter

    folder = tmp_path / "logs" / "synthetic" / "sac_t4" / "Hopper-v5" / "seed_0"
    pieces = {  # zoo run folder: (evaluation steps, returns, episode seconds)
        "Hopper-v5_1": ([1000, 2000, 3000], [1.0, 2.0, 3.0], 100.0),  # its evaluation at 3000 came after the checkpoint
        "Hopper-v5_2": ([3000, 4000], [-9.0, -9.0], 100.0),  # stopped before the next checkpoint
        "Hopper-v5_3": ([3000, 4000, 5000, 6000], [3.5, 4.0, 5.0, 6.0], 200.0),
    }
    for name, (steps, returns, seconds) in pieces.items():
        zoo = folder / "zoo" / "sac_t4" / name
        (zoo / "Hopper-v5").mkdir(parents=True)
        results = np.repeat(np.asarray(returns)[:, None], 2, axis=1)
        np.savez(zoo / "evaluations.npz", timesteps=np.array(steps), results=results, ep_lengths=np.ones_like(results))
        config = {"operator": "t4", "cap_length": 5 if name.endswith("_1") else 99}
        (zoo / "Hopper-v5" / "config.yml").write_text(yaml.safe_dump(config))
        lines = ["#" + json.dumps({"t_start": 0.0}), "r,l,t"] + [f"1.0,500,{seconds * (i + 1)}" for i in range(12)]
        (zoo / "0.monitor.csv").write_text("\n".join(lines) + "\n")
        writer = SummaryWriter(str(folder / "tb" / "Hopper-v5" / f"SACMultiStep_{name[-1]}"))
        for step in steps:
            writer.add_scalar("train/trace_length", float(name[-1]), step)
        writer.close()
    segments = [
        {"zoo": "Hopper-v5_1", "tensorboard": "tb/Hopper-v5/SACMultiStep_1", "start": 0, "wall_time_s": 0.0},
        {"zoo": "Hopper-v5_3", "tensorboard": "tb/Hopper-v5/SACMultiStep_3", "start": 2000, "wall_time_s": 450.0},
    ]
    record = {"preset": "synthetic", "variant": "sac_t4", "label": "sac_t4", "algo": "sac_t4", "env": "Hopper-v5", "seed": 0}
    record.update(steps=6000, eval_freq=1000, eval_episodes=2, params={})
    (folder / DONE).write_text(json.dumps({**record, "segments": segments}))

    (run,) = analysis.load_runs(tmp_path / "logs")
    assert run.timesteps.tolist() == [1000, 2000, 3000, 4000, 5000, 6000]
    assert run.returns.tolist() == [1.0, 2.0, 3.5, 4.0, 5.0, 6.0]
    # Segment 1: 500-step episodes of 100 s; segment 3 from 450 s, 500-step episodes of 200 s
    assert run.wall_times.tolist() == pytest.approx([200.0, 400.0, 850.0, 1250.0, 1650.0, 2050.0])
    steps, values = run.scalars["train/trace_length"]
    assert steps.tolist() == [1000, 2000, 3000, 4000, 5000, 6000] and values.tolist() == [1, 1, 3, 3, 3, 3]
    assert run.cap_length == 5  # the config of the first segment
    (folder / DONE).write_text(json.dumps({**record, "segments": segments, "wall_time_s": 2100.0}))
    analysis.analyze(tmp_path / "logs", tmp_path / "report", reps=50, command="segments")
    assert (
        "went on from checkpoints, with their number of segments: sac_t4 seed 0 (2)"
        in (tmp_path / "report" / "report.md").read_text()
    )


# ---------------------------------------------------------------------------------- presets


def test_presets():
    quick = presets.get_preset("quick")
    assert quick.n_runs == 42 and len(plan(quick)) == 42
    names = {variant.name for variant in quick.variants}
    assert {"sac", "sac_n5", "sac_nstep", "sac_pql", "sac_retrace", "sac_t4", "sac_t4_coupling"} == names
    keys = {spec.folder("logs") for spec in plan(quick)}
    assert len(keys) == 42  # every (variant, env, seed) has its own folder
    assert plan(quick)[0].seed == 0 and plan(quick)[-1].seed == 2  # seed-major
    ablation = presets.get_preset("ablation")
    caps = {(v.algo, dict(v.params)["cap_length"]) for v in ablation.variants}
    assert caps == {(f"sac_{op}", str(cap)) for op in ("t4", "pql", "nstep") for cap in (3, 5, 10, 20)}
    paper = presets.get_preset("paper")
    assert {b.env for b in paper.envs} == set(presets.MUJOCO) and all(b.steps == 1_000_000 for b in paper.envs)
    assert len(paper.seeds) == 10 and {v.backbone for v in paper.variants} == {"sac", "td3"}
    paper_plan = plan(paper)
    assert all(spec.env == "Hopper-v5" for spec in paper_plan if "_cap" in spec.variant.name)
    assert len(paper_plan) == 14 * 5 * 10 + 9 * 10
    cost = presets.estimate_cost(paper)
    assert cost["runs"] == len(paper_plan) and 1_000 < cost["core_hours"] < 10_000


def test_walker_preset_is_the_packaged_walker2d_at_100k_steps():
    walker = presets.get_preset("walker")
    (budget,) = walker.envs
    assert (budget.env, budget.steps, budget.eval_freq, budget.eval_episodes) == ("Walker2d-v5", 100_000, 5_000, 10)
    first = {"sac", "sac_n5", "sac_pql", "sac_t4", "sac_t4_coupling"}  # the runs of the preset's commit, 60ded34
    later = {f"sac_t4_k20_c{presets.CHUNK_LENGTH}", "tqc", "tqc_t4"}
    assert {v.name for v in walker.variants} == first | later
    assert walker.seeds == (0, 1, 2, 3, 4)
    assert walker.t4 == ("sac_t4", "sac_t4_coupling", f"sac_t4_k20_c{presets.CHUNK_LENGTH}", "tqc_t4")
    assert set(walker.t4) | set(walker.baselines) == {v.name for v in walker.variants}
    assert dict(budget.params) == dict(presets.HOPPER_BUDGET.params)  # fused Adam for every variant, as on Hopper
    assert budget.checkpoint_freq == 10_000 and budget.checkpoint_freq % budget.eval_freq == 0
    commands = {spec.variant.name: spec.command(Path(".")) for spec in plan(walker) if spec.seed == 0}
    assert commands["sac_t4_coupling"][commands["sac_t4_coupling"].index("--algo") + 1] == "sac_t4"
    assert "operator_kwargs:dict(disagreement='coupling')" in commands["sac_t4_coupling"] and "n_steps:5" in commands["sac_n5"]
    chunked = commands[f"sac_t4_k20_c{presets.CHUNK_LENGTH}"]
    assert "cap_length:20" in chunked and f"chunk_length:{presets.CHUNK_LENGTH}" in chunked
    assert commands["tqc"][commands["tqc"].index("--algo") + 1] == "tqc"
    cost = presets.estimate_cost(walker.select(variants=sorted(first)))
    assert cost["runs"] == 25 and 6 < cost["core_hours"] < 11
    assert presets.estimate_cost(walker)["runs"] == 40


def test_walker_td3_preset_is_the_walker_protocol_on_the_td3_backbone():
    walker, td3 = presets.get_preset("walker"), presets.get_preset("walker-td3")
    assert td3.envs == walker.envs and td3.seeds == walker.seeds and td3.n_runs == 25
    assert [v.name for v in td3.variants] == ["td3", "td3_n5", "td3_pql", "td3_retrace", "td3_t4"]
    assert td3.t4 == ("td3_t4",) and set(td3.baselines) == {"td3", "td3_n5", "td3_pql", "td3_retrace"}
    commands = {spec.variant.name: spec.command(Path(".")) for spec in plan(td3) if spec.seed == 0}
    assert {name: command[command.index("--algo") + 1] for name, command in commands.items()} == {
        "td3": "td3",
        "td3_n5": "td3",
        "td3_pql": "td3_pql",
        "td3_retrace": "td3_retrace",
        "td3_t4": "td3_t4",
    }
    assert "n_steps:5" in commands["td3_n5"] and "-conf" in commands["td3"]
    assert "operator_kwargs:dict(disagreement='paper')" in commands["td3_t4"]
    # the one-step baseline shares every backbone hyperparameter with the multi-step variants, exploration noise included
    config = baseline_config("td3", "Walker2d-v5")["Walker2d-v5"]
    assert config["noise_type"] == "normal" and config["noise_std"] == 0.1 and config["policy_delay"] == 2
    assert config["target_policy_noise"] == 0.2 and config["target_noise_clip"] == 0.5 and "cap_length" not in config


def test_walker_tuned_preset_runs_each_study_best_on_fresh_seeds_with_the_walker_protocol():
    walker, tuned = presets.get_preset("walker"), presets.get_preset("walker-tuned")
    assert tuned.envs == walker.envs and tuned.n_runs == 15
    assert tuned.seeds == (100, 101, 102, 103, 104) and not set(tuned.seeds) & set(walker.seeds)
    assert tuned.t4 == ("sac_t4_tuned",) and tuned.baselines == ("sac_tuned", "sac_pql_tuned")
    commands = {spec.variant.name: spec.command(Path(".")) for spec in plan(tuned) if spec.seed == 100}
    algos = {name: command[command.index("--algo") + 1] for name, command in commands.items()}
    assert algos == {"sac_t4_tuned": "sac_t4", "sac_tuned": "sac", "sac_pql_tuned": "sac_pql"}
    # the studies' best trials (benchmarks/walker-tuned/trials_*.csv), the corrected operators at the studies' chunk length
    trials = Path(__file__).resolve().parents[1] / "benchmarks" / "walker-tuned"
    best = {}
    for study in ("sac_t4", "sac", "sac_pql"):
        with open(trials / f"trials_{study}.csv", newline="") as handle:
            rows = [row for row in csv.DictReader(handle) if row["state"] == "COMPLETE"]
        best[study] = max(rows, key=lambda row: float(row["value"]))
    t4, pql = commands["sac_t4_tuned"], commands["sac_pql_tuned"]
    assert f"cap_length:{best['sac_t4']['cap_length']}" in t4 and f"lambda_:{best['sac_t4']['lambda_']}" in t4
    assert f"operator_kwargs:dict(disagreement='{best['sac_t4']['disagreement']}')" in t4
    assert f"n_steps:{best['sac']['n_steps']}" in commands["sac_tuned"] and "-conf" in commands["sac_tuned"]
    assert f"cap_length:{best['sac_pql']['cap_length']}" in pql and f"lambda_:{best['sac_pql']['lambda_']}" in pql
    assert all(f"chunk_length:{presets.CHUNK_LENGTH}" in command for command in (t4, pql))
    assert "chunk_length" not in " ".join(commands["sac_tuned"])


def test_hopper_chunks_preset_pairs_each_chunked_t4_with_its_independent_twin():
    chunks = presets.get_preset("hopper-chunks")
    (budget,) = chunks.envs
    assert budget == presets.HOPPER_BUDGET and chunks.seeds == (0, 1, 2, 3, 4)
    c = presets.CHUNK_LENGTH
    assert chunks.t4 == (f"sac_t4_k5_c{c}", f"sac_t4_k20_c{c}") and chunks.baselines == ("sac_t4_k5_c1", "sac_t4_k20_c1")
    commands = {spec.variant.name: spec.command(Path(".")) for spec in plan(chunks) if spec.seed == 0}
    assert len(commands) == 4 and all(command[command.index("--algo") + 1] == "sac_t4" for command in commands.values())
    assert "cap_length:20" in commands[f"sac_t4_k20_c{c}"] and f"chunk_length:{c}" in commands[f"sac_t4_k20_c{c}"]
    assert "cap_length:5" in commands["sac_t4_k5_c1"] and "chunk_length:1" in commands["sac_t4_k5_c1"]
    assert presets.estimate_cost(chunks)["runs"] == 20


def test_commands_and_baseline_yaml():
    quick = presets.get_preset("quick")
    specs = {(spec.variant.name, spec.env): spec for spec in plan(quick) if spec.seed == 1}
    coupling = specs[("sac_t4_coupling", "InvertedPendulum-v5")].command(Path("."))
    assert coupling[coupling.index("--algo") + 1] == "sac_t4" and "operator_kwargs:dict(disagreement='coupling')" in coupling
    assert coupling[coupling.index("--seed") + 1] == "1" and coupling[coupling.index("-n") + 1] == "6000"
    sb3 = specs[("sac_n5", "Pendulum-v1")].command(Path("."))
    assert "-conf" in sb3 and "n_steps:5" in sb3 and sb3[sb3.index("--algo") + 1] == "sac"
    config = baseline_config("sac", "InvertedPendulum-v5")["InvertedPendulum-v5"]
    assert config["learning_starts"] == 1000 and config["batch_size"] == 100
    assert not {"operator", "cap_length", "lambda_", "operator_kwargs", "disagreement"} & set(config)
    assert baseline_config("sac", "Pendulum-v1") == {
        "Pendulum-v1": {"n_timesteps": 20000, "policy": "MlpPolicy", "learning_rate": 1e-3}
    }  # the zoo's sac.yml entry


# ---------------------------------------------------------------------------------- the runner end to end


def run_command(args: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m sb3_t4.experiments ARGS`` in ``cwd`` (one thread unless ``env`` says), its output captured."""
    command = [sys.executable, "-m", "sb3_t4.experiments", *args]
    return subprocess.run(command, cwd=cwd, env=env or single_thread_env(), capture_output=True, text=True, timeout=300)


def benchmark(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """:func:`run_command`, which must exit with 0."""
    result = run_command(list(args), cwd)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def test_runner_end_to_end_with_resume(tmp_path):
    tiny = [
        "--preset",
        "quick",
        "--variants",
        "sac",
        "sac_t4",
        "--envs",
        "Pendulum-v1",
        "--seeds",
        "0",
        "--steps",
        "300",
        "--eval-freq",
        "100",
        "--eval-episodes",
        "1",
        "--log-dir",
        "logs",
        "--n-jobs",
        "2",
        "--progress-interval",
        "1",
        "--params",
        "policy_kwargs:dict(net_arch=[16])",
        "learning_starts:100",
    ]
    interrupted = tmp_path / "logs" / "quick" / "sac_t4" / "Pendulum-v1" / "seed_0"
    (interrupted / "zoo").mkdir(parents=True)
    (interrupted / "zoo" / "half-written").write_text("left by a killed run")

    first = benchmark("run", *tiny, cwd=tmp_path)
    assert "2 to run" in first.stdout and "runs 2/2 done" in first.stdout and "left ~" in first.stdout
    assert not (interrupted / "zoo" / "half-written").exists()  # restarted from scratch
    for variant, algo in (("sac", "sac"), ("sac_t4", "sac_t4")):
        folder = tmp_path / "logs" / "quick" / variant / "Pendulum-v1" / "seed_0"
        record = json.loads((folder / DONE).read_text())
        assert record["algo"] == algo and record["steps"] == 300 and "torch" in record["versions"]
        run = folder / "zoo" / algo / "Pendulum-v1_1"
        evaluations = np.load(run / "evaluations.npz")
        assert list(evaluations["timesteps"]) == [100, 200, 300]
        assert (run / "0.monitor.csv").is_file()
        assert list((folder / "tb").rglob("events.out.tfevents.*"))
    t4_run = tmp_path / "logs" / "quick" / "sac_t4" / "Pendulum-v1" / "seed_0"
    config = yaml.load(
        (t4_run / "zoo" / "sac_t4" / "Pendulum-v1_1" / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader
    )
    assert config["operator_kwargs"] == {"disagreement": "paper"} and config["learning_starts"] == 100
    done_before = (t4_run / DONE).stat().st_mtime

    second = benchmark("run", *tiny, cwd=tmp_path)
    assert "2 finished before (skipped), 0 to run" in second.stdout
    assert (t4_run / DONE).stat().st_mtime == done_before

    runs = analysis.load_runs(tmp_path / "logs", preset="quick")
    assert {run.variant for run in runs} == {"sac", "sac_t4"}
    t4 = next(run for run in runs if run.variant == "sac_t4")
    assert t4.operator == "t4" and t4.cap_length == 5 and "train/trace_length" in t4.scalars
    assert next(run for run in runs if run.variant == "sac").operator == "one_step"


def tiny_run(steps: int = 400, eval_freq: int = 200) -> list[str]:
    """The arguments of one tiny sac_t4 run of ``run --preset quick`` in the log dir ``logs`` (16-unit networks)."""
    return [
        *("run", "--preset", "quick", "--variants", "sac_t4", "--envs", "Pendulum-v1", "--seeds", "0"),
        *("--steps", str(steps), "--eval-freq", str(eval_freq), "--eval-episodes", "1", "--log-dir", "logs"),
        *("--progress-interval", "1", "--params", "policy_kwargs:dict(net_arch=[16])", "learning_starts:100"),
    ]


def test_a_stopped_run_goes_on_from_its_last_checkpoint(tmp_path):
    """
    ``--checkpoint-freq 200``: a grid stopped (SIGTERM) after a run's checkpoint at step 200 or later goes on from that
    checkpoint with the same command, here in another log dir that ``pack`` and ``unpack`` carried the run to; the
    run's evaluations are those of one run, its folder keeps no checkpoint once done, and a checkpoint of another spec
    is not resumed (its run restarts from scratch).
    """
    tiny = [*tiny_run(steps=600, eval_freq=100), "--checkpoint-freq", "200"]
    from sb3_t4.experiments.checkpoints import read_checkpoint

    folder = tmp_path / "logs" / "quick" / "sac_t4" / "Pendulum-v1" / "seed_0"
    command = [sys.executable, "-m", "sb3_t4.experiments", *tiny]
    first = subprocess.Popen(command, cwd=tmp_path, env=single_thread_env(), stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and first.poll() is None:
        state = read_checkpoint(folder)
        if state is not None and state["steps"] >= 200:
            break
        time.sleep(0.2)
    assert first.poll() is None, "the run ended before it was stopped"
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=60)
    stopped_at = read_checkpoint(folder)["steps"]
    assert not (folder / DONE).exists() and stopped_at in (200, 400)

    # The run goes on in another log dir, from the archive that `pack` made of this one (another machine's, say).
    packed = benchmark("pack", "--log-dir", "logs", "--out", "runs.tar.gz", cwd=tmp_path)
    assert "0 finished runs, 1 unfinished runs with their newest checkpoint" in packed.stdout
    assert benchmark("unpack", "runs.tar.gz", "--log-dir", "moved", cwd=tmp_path).returncode == 0
    shutil.rmtree(tmp_path / "logs")
    tiny[tiny.index("logs")] = "moved"
    folder = tmp_path / "moved" / "quick" / "sac_t4" / "Pendulum-v1" / "seed_0"
    assert read_checkpoint(folder)["steps"] == stopped_at

    second = benchmark(*tiny, cwd=tmp_path)
    assert "runs 1/1 done" in second.stdout
    record = json.loads((folder / DONE).read_text())
    assert [(s["zoo"], s["start"]) for s in record["segments"]] == [("Pendulum-v1_1", 0), ("Pendulum-v1_2", stopped_at)]
    assert record["wall_time_s"] > record["segments"][1]["wall_time_s"] > 0
    assert f"# resumed from the checkpoint at step {stopped_at}" in (folder / "train.log").read_text()
    assert not (folder / "checkpoint").exists()
    (run,) = analysis.load_runs(tmp_path / "moved")
    assert run.timesteps.tolist() == [100, 200, 300, 400, 500, 600]
    steps, _ = run.scalars["train/trace_length"]
    assert (np.diff(steps) > 0).all() and steps[-1] == 600
    assert np.all(np.diff(run.wall_times) > 0)

    # A checkpoint of another spec (here: a run of 500 steps) is not resumed: its folder restarts from scratch
    from sb3_t4.experiments.runner import prepare_folder

    (spec,) = plan(presets.get_preset("quick").select(variants=["sac_t4"], envs=["Pendulum-v1"], seeds=[0], steps=500))
    other = spec.folder(tmp_path / "other")
    (other / "checkpoint" / "step_200").mkdir(parents=True)
    (other / "checkpoint" / "step_200" / "model.zip").write_text("a model")
    (other / "checkpoint" / "latest.json").write_text(json.dumps({"steps": 200, "model": "step_200/model.zip"}))
    (other / "spec.json").write_text(json.dumps(dict(spec.record(), steps=600)))
    assert read_checkpoint(other) is not None
    assert prepare_folder(spec, other) is None
    assert not (other / "checkpoint").exists() and json.loads((other / "spec.json").read_text()) == spec.record()
    (other / "checkpoint" / "step_200").mkdir(parents=True)
    (other / "checkpoint" / "step_200" / "model.zip").write_text("a model")
    (other / "checkpoint" / "latest.json").write_text(json.dumps({"steps": 200, "model": "step_200/model.zip"}))
    assert prepare_folder(spec, other) == {"steps": 200, "model": "step_200/model.zip"}  # the same spec: resumed


def test_spec_mismatch_is_refused(tmp_path):
    quick = presets.get_preset("quick").select(variants=["sac"], envs=["Pendulum-v1"], seeds=[0])
    (spec,) = plan(quick)
    folder = spec.folder(tmp_path)
    folder.mkdir(parents=True)
    record = dict(spec.record(), steps=123)
    (folder / DONE).write_text(json.dumps(record))
    from sb3_t4.experiments.runner import is_done

    with pytest.raises(InputError, match="is a record of another spec"):
        is_done(folder, spec)
    (folder / DONE).write_text(json.dumps(spec.record()))
    assert is_done(folder, RunSpec(spec.preset, spec.variant, spec.budget, spec.seed))


def test_chunked_variants_are_compared_with_their_independent_twins(tmp_path):
    """The hopper-chunks layout: four T4 variants (K = 5 and 20, C = 1 and 8). Each chunked variant is compared with the
    twin of its K and C = 1, in a section of its own; the cap ablation reads the independent runs only."""
    root = tmp_path / "logs"
    finals = {(5, 1): 0.4, (5, 8): 0.6, (20, 1): 0.5, (20, 8): 0.3}
    for (cap, chunk), final in finals.items():
        config = {"operator": "t4", "cap_length": cap, "chunk_length": chunk}
        for seed in range(3):
            returns = returns_of((final + 0.01 * seed) * RAMP, HOPPER)
            fake_run(root, f"sac_t4_k{cap}_c{chunk}", "sac_t4", "Hopper-v5", seed, returns, config=config)
    out = tmp_path / "out"
    result = analysis.analyze(root, out, reps=100, command="chunks")
    pairs = {key.split(": ")[1] for key in result["poi"]}
    assert pairs == {"sac_t4_k5_c8 > sac_t4_k5_c1", "sac_t4_k20_c8 > sac_t4_k20_c1"}
    assert result["poi"]["final: sac_t4_k5_c8 > sac_t4_k5_c1"][0] == 1.0  # 0.6 against 0.4 on every seed
    assert result["poi"]["auc: sac_t4_k20_c8 > sac_t4_k20_c1"][0] == 0.0
    rows = pd.read_csv(out / "probability_of_improvement.csv", comment="#")
    assert set(rows.kind) == {"chunks"}
    report = (out / "report.md").read_text()
    assert "## Probability of improvement of sequence sampling over independent segments" in report
    assert "Probability of improvement of T4 over each baseline" not in report
    ablation = {(r["cap_length"], r["n_seeds"]) for r in result["ablation"]}
    assert ablation == {(5, 3), (20, 3)}  # the C = 1 runs only (3 seeds each, not 6)
    assert sorted(r["final"] for r in result["ablation"]) == pytest.approx([0.41, 0.51])  # seed means


# ---------------------------------------------------------------------------------- damaged log dirs


QUICK_ARGS = ["--preset", "quick", "--variants", "sac", "sac_t4", "--envs", "Pendulum-v1", "--seeds", "0", "1"]
QUICK_ARGS += ["--steps", "300", "--eval-freq", "100", "--eval-episodes", "1"]


def quick_specs() -> list[RunSpec]:
    """The runs of QUICK_ARGS: sac and sac_t4 on Pendulum-v1, seeds 0 and 1, 300 steps."""
    chosen = presets.get_preset("quick").select(
        variants=["sac", "sac_t4"], envs=["Pendulum-v1"], seeds=[0, 1], steps=300, eval_freq=100, eval_episodes=1
    )
    return plan(chosen)


def finished_like_the_runner(log_dir: Path, spec: RunSpec, final: float) -> Path:
    """A finished run folder as the runner leaves it: spec.json, train.log, the zoo's run folder, TensorBoard events
    (train/trace_length for T4) and done.json with the command (``-tb tb``) and wall time."""
    from torch.utils.tensorboard import SummaryWriter

    folder = spec.folder(log_dir)
    zoo = folder / "zoo" / spec.variant.algo / f"{spec.env}_1"
    (zoo / spec.env).mkdir(parents=True)
    (folder / "spec.json").write_text(json.dumps(spec.record()))
    (folder / "train.log").write_text("$ python -m rl_zoo3.train\n")
    results = np.array([[final - 200.0], [final - 100.0], [final]])
    np.savez(zoo / "evaluations.npz", timesteps=np.array([100, 200, 300]), results=results, ep_lengths=np.ones((3, 1)))
    config = {"operator": "t4", "cap_length": 5} if spec.variant.algo == "sac_t4" else {}
    (zoo / spec.env / "config.yml").write_text(yaml.safe_dump(config))
    writer = SummaryWriter(str(folder / "tb" / spec.env / "SACMultiStep_1"))
    for step in (100, 200, 300):
        writer.add_scalar("train/trace_length", 4.0 + spec.seed, step)
    writer.close()
    command = spec.command(folder)[1:]
    (folder / DONE).write_text(json.dumps(dict(spec.record(), command=" ".join(command), wall_time_s=30.0)))
    return folder


@pytest.fixture
def quick_logs(tmp_path):
    """The four quick runs of QUICK_ARGS, finished."""
    logs = tmp_path / "logs"
    for spec in quick_specs():
        finished_like_the_runner(logs, spec, final=-300.0 + 50 * spec.seed)
    return logs


def stat(path: Path) -> tuple[bytes, int]:
    return path.read_bytes(), path.stat().st_mtime_ns


def damage(folder: Path, form: str) -> Path:
    """Damage the run in ``folder`` as a copy can: returns the damaged file (or the missing folder)."""
    if form == "invalid JSON":
        (folder / DONE).write_text('{"preset": "quick", "variant": "sac", "al')
        return folder / DONE
    if form == "empty JSON":
        (folder / DONE).write_text("")
        return folder / DONE
    if form == "another spec":
        record = json.loads((folder / DONE).read_text())
        (folder / DONE).write_text(json.dumps(dict(record, params={**record["params"], "gamma": "0.5"})))
        return folder / DONE
    raise ValueError(form)


@pytest.mark.parametrize("form", ["invalid JSON", "empty JSON", "another spec"])
def test_a_damaged_record_is_named_in_one_line_by_every_command_and_left_as_it_is(tmp_path, quick_logs, capsys, form):
    specs = {(spec.variant.name, spec.seed): spec for spec in quick_specs()}
    broken = specs["sac", 1].folder(quick_logs)
    path = damage(broken, form)
    before = stat(path)
    reason = {"invalid JSON": "is not valid JSON (", "empty JSON": "is empty", "another spec": "is a record of another spec"}
    message = f"{path} {reason[form]}"
    pending = specs["sac_t4", 1].folder(quick_logs)  # not finished here
    (pending / DONE).unlink()

    # run: the damaged run is not started, the unfinished one is, the finished ones are skipped
    assert experiments_main(["run", *QUICK_ARGS, "--log-dir", str(quick_logs), "--dry-run"]) == 1
    out = capsys.readouterr().out
    assert "4 runs, 2 finished before (skipped), 1 not started (their records cannot be read, below), 1 to run" in out
    (line,) = [line for line in out.splitlines() if "not started:" in line]
    assert line == f"[benchmark] not started: {line.split('not started: ')[1]}" and message in line
    assert "remove the run folder or use another --log-dir" in line or "delete the folder to run the run again" in line
    planned = [line for line in out.splitlines() if line.startswith("  ")]
    assert planned == ["  " + " ".join(specs["sac_t4", 1].command(pending)[1:])]

    # list: named, counted as a run to do
    assert experiments_main(["list", "--log-dir", str(quick_logs)]) == 0
    out = capsys.readouterr().out
    if form == "another spec":  # list reads records, not specs: a finished run of the preset
        assert "cannot be read" not in out
    else:
        (line,) = [line.strip() for line in out.splitlines() if "cannot be read" in line]
        assert line.startswith(f"cannot be read (counted as to do): {message}")

    # pack: left out with its line; the others packed
    archive = tmp_path / "runs.tar"
    status = experiments_main(["pack", "--log-dir", str(quick_logs), "--out", str(archive)])
    out = capsys.readouterr().out
    with tarfile.open(archive) as tar:
        names = tar.getnames()
    if form == "another spec":
        assert status == 0 and f"quick/sac/Pendulum-v1/seed_1/{DONE}" in names
    else:
        assert status == 1 and "and 1 runs that cannot be read" in out
        (line,) = [line.strip() for line in out.splitlines() if "cannot be read):" in line]
        assert line.startswith(f"left out (cannot be read): {message}")
        assert not any(name.startswith("quick/sac/Pendulum-v1/seed_1") for name in names)
        assert f"quick/sac/Pendulum-v1/seed_0/{DONE}" in names

    # unpack, over this log dir, of a sound copy of every run: the damaged one is kept as it is, with its line
    sound = tmp_path / "sound"
    for spec in specs.values():
        finished_like_the_runner(sound, spec, final=-300.0)
    pack(sound, tmp_path / "sound.tar")
    status = experiments_main(["unpack", str(tmp_path / "sound.tar"), "--log-dir", str(quick_logs)])
    out = capsys.readouterr().out
    if form == "another spec":  # a finished run: kept, as far on as the archive's
        assert status == 0 and "0 runs unpacked, 1 replaced by the archive's (further on), 3 kept" in out
    else:
        assert status == 1 and "0 runs unpacked, 1 replaced by the archive's (further on), 2 kept" in out
        (line,) = [line for line in out.splitlines() if "not unpacked:" in line]
        assert "quick/sac/Pendulum-v1/seed_1: the log dir's copy is kept as it is: " + message in line

    # analyze: the report of the others, the damaged run listed with its reason (another spec: it is a finished run)
    report = tmp_path / "report"
    argv = ["analyze", "--log-dir", str(quick_logs), "--out", str(report), "--reps", "50", "--random-episodes", "2"]
    assert experiments_main(argv) == 0
    out = capsys.readouterr().out
    text = (report / "report.md").read_text()
    if form == "another spec":
        assert "left out" not in out and "Runs left out" not in text
    else:
        assert out.count("left out: ") == 1 and f"left out: {broken} (left out): {message}" in out
        assert "## Runs left out: files that cannot be read" in text and f"- {broken} (left out): {message}" in text
        assert "**3** (presets: quick), and 1 that cannot be read (left out, listed below)" in text
        scores = pd.read_csv(report / "scores.csv", comment="#")
        assert sorted(zip(scores.variant, scores.seed, strict=True)) == [("sac", 0), ("sac_t4", 0), ("sac_t4", 1)]
    assert stat(path) == before  # no command rewrote the damaged file


def test_analyze_reads_the_runs_that_remain_and_lists_the_others(tmp_path, capsys):
    """
    A truncated evaluations.npz, a done.json copied into another run's folder and a missing TensorBoard folder: the
    first two runs are left out, the third is read without its scalars, all three are listed with their reason; the
    comparisons are those of the log dir without the two runs, marked interim where a variant has fewer seeds than the
    preset's three.
    """
    damaged, clean = tmp_path / "damaged", tmp_path / "clean"
    t4 = {"operator": "t4", "cap_length": 5}
    for root in (damaged, clean):
        for seed in range(3):
            for env, reference in (("Hopper-v5", HOPPER), ("Walker2d-v5", WALKER)):
                fake_run(root, "a", "sac", env, seed, returns_of((0.2 + 0.1 * seed) * RAMP, reference))
                scalars = {"train/trace_length": [(500, 4.0 + seed), (2500, 3.0 + seed)]}
                returns = returns_of((0.3 + 0.05 * seed) * RAMP, reference)
                folder = fake_run(root, "b", "sac_t4", env, seed, returns, t4, scalars)
                record = json.loads((folder / DONE).read_text())  # started by the runner, with its TensorBoard folder
                (folder / DONE).write_text(json.dumps(dict(record, command="-m rl_zoo3.train --algo sac_t4 -tb tb")))
    run = damaged / "synthetic" / "{}" / "{}" / "seed_{}"
    npz = Path(str(run).format("b", "Hopper-v5", 2)) / "zoo" / "sac_t4" / "Hopper-v5_1" / "evaluations.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    misplaced = Path(str(run).format("a", "Hopper-v5", 1)) / DONE
    misplaced.write_bytes((Path(str(run).format("a", "Hopper-v5", 0)) / DONE).read_bytes())
    shutil.rmtree(Path(str(run).format("b", "Walker2d-v5", 1)) / "tb")
    for variant, env, seed in (("b", "Hopper-v5", 2), ("a", "Hopper-v5", 1)):
        shutil.rmtree(clean / "synthetic" / variant / env / f"seed_{seed}")
    before = {path: stat(path) for path in damaged.rglob("*") if path.is_file()}

    out = tmp_path / "report"
    argv = ["analyze", "--log-dir", str(damaged), "--out", str(out), "--reps", "200"]
    assert experiments_main(argv) == 0
    console = capsys.readouterr().out.splitlines()
    result = analysis.analyze(clean, tmp_path / "clean_report", reps=200, command="clean")
    report = (out / "report.md").read_text()
    lines = [line for line in report.splitlines() if line.startswith("- " + str(damaged))]
    assert console == [f"left out: {line[2:]}" for line in lines] and len(lines) == 3
    assert f"{npz.parents[3]} (left out): {npz} cannot be read (BadZipFile: " in lines[1]
    assert lines[0].startswith(
        f"- {misplaced.parent} (left out): {misplaced} is the record of the run synthetic/a/Hopper-v5/seed_0, not of this"
    )
    tb = Path(str(run).format("b", "Walker2d-v5", 1)) / "tb"
    assert lines[2].startswith(f"- {tb.parent} (its TensorBoard scalars left out): {tb} holds no TensorBoard events")
    assert "**10** (presets: synthetic), and 2 that cannot be read (left out, listed below)" in report

    rows = pd.read_csv(out / "probability_of_improvement.csv", comment="#")
    expected = pd.read_csv(tmp_path / "clean_report" / "probability_of_improvement.csv", comment="#")
    columns = ["score", "x", "y", "p_x_better", "ci_low", "ci_high", "n_x", "n_y", "interim"]
    pd.testing.assert_frame_equal(rows[columns], expected[columns])
    assert set(zip(rows.n_x, rows.n_y, rows.interim, strict=True)) == {(2, 2, True)}
    assert "(interim: 2 of 3 seeds)" in report and "3 of them are read on fewer seeds than their preset runs" in report
    assert result["seeds"] == {"a": {"used": 2, "expected": 3}, "b": {"used": 2, "expected": 3}}
    scores = pd.read_csv(out / "aggregates.csv", comment="#")
    pd.testing.assert_frame_equal(scores, pd.read_csv(tmp_path / "clean_report" / "aggregates.csv", comment="#"))
    trace = pd.read_csv(out / "trace_length.csv", comment="#")
    assert dict(trace.groupby("env").n_seeds.max()) == {"Hopper-v5": 2, "Walker2d-v5": 2}  # Walker's seed 1 has none
    assert {path: stat(path) for path in damaged.rglob("*") if path.is_file()} == before


def test_a_checkpoint_that_cannot_be_read_or_has_no_spec_is_neither_resumed_nor_deleted(tmp_path, quick_logs, capsys):
    """
    Without done.json, a run folder goes on from its checkpoint or is deleted and started again; a checkpoint whose
    ``spec.json`` is missing, or whose ``latest.json`` is cut short, is neither: ``run`` does not start the run and
    ``pack`` leaves it out, each naming the file. A finished run without ``spec.json`` is still finished.
    """
    from sb3_t4.experiments.runner import read_record

    specs = {(spec.variant.name, spec.seed): spec for spec in quick_specs()}
    (specs["sac", 0].folder(quick_logs) / "spec.json").unlink()  # finished: done.json is enough
    no_spec, cut = specs["sac", 1].folder(quick_logs), specs["sac_t4", 0].folder(quick_logs)
    for folder in (no_spec, cut):
        (folder / DONE).unlink()
        (folder / "checkpoint" / "step_200").mkdir(parents=True)
        (folder / "checkpoint" / "step_200" / "model.zip").write_bytes(b"a model")
        (folder / "checkpoint" / "latest.json").write_text(json.dumps({"steps": 200, "model": "step_200/model.zip"}))
    (no_spec / "spec.json").unlink()
    (cut / "checkpoint" / "latest.json").write_text('{"steps": 200, "mod')
    before = {path: stat(path) for path in quick_logs.rglob("*") if path.is_file()}
    assert read_record(specs["sac", 0].folder(quick_logs), specs["sac", 0]).finished
    assert read_record(specs["sac_t4", 1].folder(quick_logs)).finished

    assert experiments_main(["run", *QUICK_ARGS, "--log-dir", str(quick_logs), "--dry-run"]) == 1
    out = capsys.readouterr().out
    assert "4 runs, 2 finished before (skipped), 2 not started (their records cannot be read, below), 0 to run" in out
    refused = [line for line in out.splitlines() if line.startswith("[benchmark] not started: ")]
    assert len(refused) == 2
    assert any(f"{no_spec / 'spec.json'} is missing, so the checkpoint at step 200 is of no known spec" in x for x in refused)
    assert any(f"{cut / 'checkpoint' / 'latest.json'} cannot be read (" in line for line in refused)
    assert all(line.endswith("or delete the folder to run the run from step 0") for line in refused)

    assert experiments_main(["pack", "--log-dir", str(quick_logs), "--out", str(tmp_path / "runs.tar")]) == 1
    out = capsys.readouterr().out
    assert "2 finished runs, 0 unfinished runs with their newest checkpoint; left out 0 unfinished runs without one" in out
    assert out.count("left out (cannot be read): ") == 2
    assert {path: stat(path) for path in quick_logs.rglob("*") if path.is_file()} == before


def test_run_leaves_a_damaged_run_as_it_is_and_runs_the_rest(tmp_path, quick_logs):
    """A real (tiny) grid: the run with a damaged done.json is not started and not deleted, the unfinished one is run,
    and the command exits with status 1 after the others, naming the file."""
    specs = {(spec.variant.name, spec.seed): spec for spec in quick_specs()}
    broken, pending = specs["sac_t4", 0].folder(quick_logs), specs["sac", 1].folder(quick_logs)
    (broken / DONE).write_text("")
    shutil.rmtree(pending)
    before = {path: stat(path) for path in broken.rglob("*") if path.is_file()}
    tiny = ["--params", "policy_kwargs:dict(net_arch=[16])", "learning_starts:100", "--progress-interval", "1"]
    command = [sys.executable, "-m", "sb3_t4.experiments", "run", *QUICK_ARGS, *tiny, "--log-dir", str(quick_logs)]
    result = subprocess.run(command, env=single_thread_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"[benchmark] not started: {broken / DONE} is empty: copy the run folder again" in result.stdout
    assert "runs 1/1 done (0 running, 0 failed)" in result.stdout and "Traceback" not in result.stderr
    assert json.loads((pending / DONE).read_text())["seed"] == 1
    assert {path: stat(path) for path in broken.rglob("*") if path.is_file()} == before


@pytest.mark.parametrize(
    "content, reason",
    [
        (b"", "is empty"),
        (b"  \n", "is empty"),
        (b"\xff\xfe{", "is not text"),
        (b'{"preset": ', "is not valid JSON (Expecting value"),
        (b"[1, 2]", "is not a run record (a JSON list, not an object)"),
        (b'{"preset": "quick"}', "is not a run record (no variant, algo, env, seed, steps, eval_freq, eval_episodes)"),
        ("seed", "is not a run record (seed is '0', not an integer)"),
        ("steps", "is not a run record (steps is True, not an integer)"),
        ("variant", "is not a run record (variant is '', not a name)"),
    ],
)
def test_a_run_record_is_read_with_what_is_wrong_with_it(content, reason):
    from sb3_t4.experiments.runner import parse_record

    (spec,) = [spec for spec in quick_specs() if spec.variant.name == "sac" and spec.seed == 0]
    record = dict(spec.record(), command="-m rl_zoo3.train", wall_time_s=1.0)
    assert parse_record(json.dumps(record).encode()) == record
    if isinstance(content, str):  # a record with one wrong value
        content = json.dumps(dict(record, **{content: {"seed": "0", "steps": True, "variant": ""}[content]})).encode()
    with pytest.raises(ValueError) as error:
        parse_record(content)
    assert str(error.value).startswith(reason)


def test_load_runs_warns_about_each_run_it_leaves_out(tmp_path):
    """A ``segments`` list in done.json that cannot be read leaves its run out, with a warning naming the file."""
    fake_run(tmp_path, "a", "sac", "Hopper-v5", 0, returns_of(0.5 * RAMP, HOPPER))
    folder = fake_run(tmp_path, "a", "sac", "Hopper-v5", 1, returns_of(0.5 * RAMP, HOPPER))
    record = json.loads((folder / DONE).read_text())
    (folder / DONE).write_text(json.dumps(dict(record, segments=[{"zoo": "Hopper-v5_1"}])))  # no "start"
    with pytest.warns(UserWarning, match=f"{folder / DONE} lists segments that cannot be read \\(KeyError: 'start'\\)"):
        (run,) = analysis.load_runs(tmp_path)
    assert run.seed == 0


# ---------------------------------------------------------------------------------- one driver per preset folder

#: One tiny sac_t4 run through the command line (a few seconds of training); the log dir is the test's ``logs``.
ONE_RUN = tiny_run()
ONE_FOLDER = Path("logs") / "quick" / "sac_t4" / "Pendulum-v1" / "seed_0"


def start_driver(args: list[str], cwd: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "sb3_t4.experiments", *args]
    pipe = subprocess.PIPE
    return subprocess.Popen(command, cwd=cwd, env=single_thread_env(), stdout=pipe, stderr=pipe, text=True)


def zoo_child(parent: int) -> int | None:
    """The pid of the live zoo process that ``parent`` started, once its run trains (its Monitor file exists)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            arguments = (entry / "cmdline").read_bytes().split(b"\0")
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue
        if int(fields[1]) == parent and fields[0] != "Z" and b"rl_zoo3.train" in arguments:
            if list(cwd.glob("zoo/*/*_1/0.monitor.csv")):
                return int(entry.name)
    return None


def running(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_second_driver_on_a_running_grid_refuses_in_one_line_and_the_first_finishes(tmp_path):
    """
    The issue's case: a second ``run`` on the log dir of a running one. The second stops at once with one line naming
    the first (host, pid, since when) and what to do, exit status 2, having changed nothing; the first finishes its run
    with exit status 0. The first's zoo process is held (SIGSTOP) while the second runs, so that it cannot end first.
    """
    import platform

    from sb3_t4.experiments.grid import DRIVER_LOCK

    first = start_driver(ONE_RUN, tmp_path)
    try:
        zoo = wait_until(lambda: zoo_child(first.pid), "the first driver's zoo run to train", timeout=240)
        folder = tmp_path / ONE_FOLDER
        before = {path: path.stat().st_mtime_ns for path in folder.rglob("*") if path.is_file()}
        os.kill(zoo, signal.SIGSTOP)
        try:
            second = run_command(ONE_RUN, tmp_path)
            after = {path: path.stat().st_mtime_ns for path in folder.rglob("*") if path.is_file()}
        finally:
            os.kill(zoo, signal.SIGCONT)
        error = second.stderr.strip()
        assert second.returncode == 2, second.stdout + second.stderr
        assert len(error.splitlines()) == 1 and "Traceback" not in error, error
        holder = f"(host {platform.node()}, pid {first.pid}, since "
        assert f"{Path('logs') / 'quick'} is in use by another driver {holder}" in error
        assert "then run this command again (finished runs are kept), or use another --log-dir" in error
        assert second.stdout == ""  # refused before it planned anything
        assert after == before  # the first's run folder untouched
        assert running(zoo)
        output, errors = first.communicate(timeout=240)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, output + errors
    assert "runs 1/1 done (0 running, 0 failed)" in output
    assert (folder / DONE).is_file() and (folder / "train.log").read_text().count("$ ") == 1
    assert not (tmp_path / "logs" / "quick" / DRIVER_LOCK).exists()  # released at the end


def test_a_driver_killed_with_sigkill_leaves_its_lock_to_the_next_one(tmp_path):
    """A driver killed with SIGKILL mid-run: its zoo process dies with it (no run goes on writing into the folder), its
    lock stays behind, and the next driver on this host takes it over at once, says so, and runs the grid to the end."""
    from sb3_t4.experiments.grid import DRIVER_LOCK
    from sb3_t4.experiments.locks import read_holder

    first = start_driver(ONE_RUN, tmp_path)
    try:
        zoo = wait_until(lambda: zoo_child(first.pid), "the first driver's zoo run to train", timeout=240)
    finally:
        first.kill()
        first.communicate(timeout=30)
    lock = tmp_path / "logs" / "quick" / DRIVER_LOCK
    assert read_holder(lock).pid == first.pid  # left behind
    wait_until(lambda: not running(zoo), "the killed driver's zoo process to die with it", timeout=30)
    folder = tmp_path / ONE_FOLDER
    assert not (folder / DONE).exists()

    second = run_command(ONE_RUN, tmp_path)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "took over the lock of a driver that is gone (host " in second.stdout
    assert f", pid {first.pid}, since " in second.stdout
    assert "1 runs, 0 finished before (skipped), 1 to run" in second.stdout and "runs 1/1 done" in second.stdout
    assert (folder / DONE).is_file() and (folder / "train.log").read_text().count("$ ") == 1  # restarted cleanly
    assert not lock.exists()


def write_holder(path: Path, **fields) -> None:
    """A lock file as another process would have left it: this process's identity with ``fields`` changed."""
    from sb3_t4.experiments.locks import FolderLock

    path.unlink(missing_ok=True)
    with FolderLock(path) as mine:
        content = json.loads(path.read_text())
        assert mine.held
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**content, "token": "theirs", **fields}))


def test_a_lock_is_refused_while_its_holder_lives_and_taken_over_once_it_is_gone(tmp_path):
    """
    Who holds a lock, by the rules of :mod:`sb3_t4.experiments.locks`: on this host, a live process (not a zombie, not
    a reused pid); on another host, a heartbeat younger than ``stale_s``. A refusal names the holder; a lock of a dead
    holder is taken over; a damaged lock file is left alone until it is old.
    """
    from sb3_t4.experiments.locks import FolderLock, LockHeld, read_holder

    path = tmp_path / "logs" / "quick" / ".driver.lock"
    held = FolderLock(path, what="driver", refused="wait", heartbeat_s=0.1).acquire()
    beat = read_holder(path).heartbeat
    with pytest.raises(LockHeld, match=rf"{path.parent} is in use by another driver \(host .+, pid {os.getpid()}, since "):
        FolderLock(path, what="driver").acquire()
    wait_until(lambda: read_holder(path).heartbeat > beat, "a heartbeat", timeout=10)
    path.write_text(path.read_text().replace(held.holder.token, "another"))  # another process replaced it
    wait_until(lambda: held.lost, "the holder to see that it lost its lock", timeout=10)
    held.release()
    assert path.read_text().count("another") == 1  # not its lock any more: left as it is
    path.unlink()
    FolderLock(path).acquire().release()
    assert path.parent.is_dir()  # not created by that lock: kept
    shutil.rmtree(tmp_path / "logs")
    FolderLock(path).acquire().release()
    assert not (tmp_path / "logs").exists()  # the folders a lock created, removed once empty

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        cases = {
            "ended": ({"pid": ended.pid}, True),
            "reused pid": ({"pid": sleeper.pid}, True),  # alive, but not the process that took the lock
            "alive": ({"pid": sleeper.pid, "process_start": None}, False),
            "another host, beating": ({"host": "elsewhere", "heartbeat": time.time() - 10}, False),
            "another host, silent": ({"host": "elsewhere", "heartbeat": time.time() - 400}, True),
            "another boot, silent": ({"boot": "another", "heartbeat": time.time() - 400}, True),
        }
        for name, (fields, taken) in cases.items():
            write_holder(path, **fields)
            lock = FolderLock(path, stale_s=300)
            if taken:
                lock.acquire()
                assert lock.took_over is not None and lock.took_over.token == "theirs", name
                assert read_holder(path).token == lock.holder.token, name
                lock.release()
            else:
                with pytest.raises(LockHeld) as refused:
                    lock.acquire()
                assert refused.value.holder.token == "theirs" and read_holder(path).token == "theirs", name
                if "host" in fields:
                    assert re.search(r"last heartbeat 1\d s ago\)", str(refused.value)), refused.value
    finally:
        sleeper.kill()
        sleeper.wait()
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    wait_until(lambda: not running(zombie.pid), "the child to end", timeout=10)  # ended, not reaped: a zombie
    write_holder(path, pid=zombie.pid, process_start=None)
    with FolderLock(path) as lock:
        assert lock.took_over.pid == zombie.pid
    zombie.wait()

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{not json")
    with pytest.raises(LockHeld, match="is not a lock file this version reads: remove it if no process works in"):
        FolderLock(path).acquire()
    assert path.read_text() == "{not json"
    old = time.time() - 400
    os.utime(path, (old, old))
    FolderLock(path).acquire().release()

    # a waiting acquire gets the lock once its holder releases it
    first = FolderLock(path).acquire()
    threading.Timer(0.5, first.release).start()
    second = FolderLock(path).acquire(wait_s=20, poll_s=0.1)
    assert second.held and second.took_over is None
    second.release()


def test_a_finished_run_is_never_deleted_whatever_was_planned(tmp_path):
    """
    The deletion guard, independent of the locks: a run folder that holds ``done.json`` when it would be deleted is
    kept, as it is, by every path that deletes (``prepare_folder``, the local backend, the Ray driver laying out a
    worker's folder); the run counts as finished.
    """
    from sb3_t4.experiments.backends.core import KEPT
    from sb3_t4.experiments.backends.local import LocalBackend
    from sb3_t4.experiments.backends.ray_cluster import _pack, _unpack
    from sb3_t4.experiments.runner import FinishedRunError, prepare_folder, remove_run_folder

    (spec,) = plan(presets.get_preset("quick").select(variants=["sac_t4"], envs=["Pendulum-v1"], seeds=[0]))
    folder = spec.folder(tmp_path)

    def finished() -> dict[str, bytes]:
        shutil.rmtree(folder, ignore_errors=True)
        (folder / "checkpoint" / "step_200").mkdir(parents=True)
        (folder / "checkpoint" / "step_200" / "model.zip").write_text("a model")
        (folder / "checkpoint" / "latest.json").write_text(json.dumps({"steps": 200, "model": "step_200/model.zip"}))
        (folder / "spec.json").write_text(json.dumps(spec.record()))
        (folder / DONE).write_text(json.dumps(spec.record()))
        return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}

    content = finished()
    for remove in (lambda: remove_run_folder(folder), lambda: prepare_folder(spec, folder)):
        with pytest.raises(FinishedRunError, match=f"{folder} holds done.json: a finished run is never deleted"):
            remove()
        assert {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()} == content
        assert not folder.with_name(folder.name + ".removing").exists()

    backend = LocalBackend(1)  # planned as unfinished, finished by the time its turn comes
    backend.open(tmp_path, {}, print)
    backend.submit([spec])
    (outcome,) = backend.poll()
    assert outcome.ok and outcome.status == KEPT and not backend.jobs
    assert {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()} == content

    worker = tmp_path / "worker"
    (worker / "zoo").mkdir(parents=True)
    (worker / "train.log").write_text("another attempt")
    with pytest.raises(FinishedRunError):
        _unpack(_pack(worker), folder)
    assert {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()} == content
    assert not list(folder.parent.glob("*.incoming"))

    (folder / DONE).unlink()  # an unfinished leftover: removed
    _unpack(_pack(worker), folder)
    assert (folder / "train.log").read_text() == "another attempt" and not (folder / "checkpoint").exists()


# ---------------------------------------------------------------------------------- a full device

ENOSPC_HOOK = Path(__file__).resolve().parent / "enospc"  # sitecustomize: SB3_T4_TEST_ENOSPC=PATTERN fails those writes
#: What a stopped one-run grid keeps when its run has no checkpoint.
ZERO_KEPT = (
    "kept 0 finished runs and the last complete checkpoint of 0 unfinished runs (1 other unfinished run without one starts "
    "again from step 0); "
)
FULL_LINE = r"the device holding (?P<path>\S+) is full \((?P<free>[0-9.]+ [KMGT]?B) free\)"


def full_env(pattern: str) -> dict[str, str]:
    """The environment of a driver whose zoo processes find the device full at the files matching ``pattern``."""
    root = str(Path(__file__).resolve().parents[1])
    return single_thread_env(PYTHONPATH=f"{ENOSPC_HOOK}{os.pathsep}{root}", SB3_T4_TEST_ENOSPC=pattern)


def one_error_line(result: subprocess.CompletedProcess | str) -> str:
    error = (result if isinstance(result, str) else result.stderr).strip()
    assert len(error.splitlines()) == 1 and "Traceback" not in error, error
    return error


def test_a_checkpoint_that_fills_the_device_stops_the_grid_and_the_same_command_goes_on(tmp_path):
    """
    Two runs, one at a time, checkpointed every 200 steps; the device is full when sac_t4 writes the replay buffer of
    its checkpoint at step 400 (in its zoo process). That checkpoint never replaces the one of step 200 (its partial
    files are gone), the zoo process says so in one line and exits 75, and the driver stops with one line (which
    device, how much is free, what was kept: the finished sac run, sac_t4's checkpoint) and exit status 75. With room
    again, the same command skips the finished run and goes on with sac_t4 from step 200.
    """
    from sb3_t4.experiments.checkpoints import read_checkpoint

    args = [*ONE_RUN, "--checkpoint-freq", "200"]
    args[args.index("400")] = "600"
    args[args.index("--variants") + 1 : args.index("--envs")] = ["sac", "sac_t4"]
    folder = tmp_path / ONE_FOLDER
    done_run = tmp_path / "logs" / "quick" / "sac" / "Pendulum-v1" / "seed_0"
    stopped = run_command(args, tmp_path, full_env(f"*{ONE_FOLDER}/checkpoint/step_400.tmp/replay_buffer.pkl"))
    assert stopped.returncode == 75, stopped.stdout + stopped.stderr
    error = one_error_line(stopped)
    match = re.search(FULL_LINE, error)
    assert match and match["path"].endswith(str(ONE_FOLDER)), error
    assert error.endswith(
        ": stopped the workers; kept 1 finished run and the last complete checkpoint of 1 unfinished run; "
        "the same command goes on once there is room"
    ), error
    assert re.search(rf"sac_t4 Pendulum-v1 seed 0: FAILED \({FULL_LINE}, see .+train.log\)", stopped.stdout)
    assert (done_run / DONE).is_file() and not (folder / DONE).exists()
    assert sorted(p.name for p in (folder / "checkpoint").iterdir()) == ["latest.json", "step_200"]
    assert read_checkpoint(folder)["steps"] == 200
    log = (folder / "train.log").read_text()
    assert re.search(rf"the checkpoint of step 400 not written: {FULL_LINE}; the checkpoint of step 200 is kept\n", log)
    assert "Traceback" not in log

    again = run_command(args, tmp_path, single_thread_env())
    assert again.returncode == 0, again.stdout + again.stderr
    assert "2 runs, 1 finished before (skipped), 1 to run" in again.stdout and "runs 1/1 done" in again.stdout
    assert "# resumed from the checkpoint at step 200" in (folder / "train.log").read_text()
    record = json.loads((folder / DONE).read_text())
    assert [(s["zoo"], s["start"]) for s in record["segments"]] == [("Pendulum-v1_1", 0), ("Pendulum-v1_2", 200)]


def test_a_zoo_file_that_fills_the_device_stops_the_grid_in_one_line(tmp_path):
    """The zoo's own write fails (its evaluations.npz): its traceback in train.log tells the driver that the device is
    full, and the driver stops with the same one line and exit status 75 instead of reporting a failed run."""
    stopped = run_command(ONE_RUN, tmp_path, full_env(f"*{ONE_FOLDER}/zoo/*/evaluations.npz"))
    assert stopped.returncode == 75, stopped.stdout + stopped.stderr
    error = one_error_line(stopped)
    assert re.search(FULL_LINE, error) and ZERO_KEPT in error, error
    assert "No space left on device" in (tmp_path / ONE_FOLDER / "train.log").read_text()  # the zoo's own traceback
    assert not (tmp_path / ONE_FOLDER / DONE).exists()


@pytest.mark.parametrize("target", ["spec.json", "done.json"])
def test_a_record_that_fills_the_device_stops_the_driver_in_one_line(tmp_path, monkeypatch, capsys, target):
    """
    The driver's own writes: ``spec.json`` as a run starts, ``done.json`` as it ends (the write creates the temporary
    file, then fails). One line, exit status 75, no temporary file left, no ``done.json``; a run whose ``done.json``
    could not be written keeps its checkpoint.
    """
    import builtins

    from sb3_t4.experiments import checkpoints, runner

    real = builtins.open

    def full(path, mode="r", *args, **kwargs):
        handle = real(path, mode, *args, **kwargs)
        if "w" in mode and Path(path).name == f"{target}.tmp":
            handle.close()
            raise OSError(28, "No space left on device", str(path))
        return handle

    module = checkpoints if target == "spec.json" else runner  # write_json, write_done
    monkeypatch.setattr(module, "open", full, raising=False)
    monkeypatch.chdir(tmp_path)
    assert experiments_main([*ONE_RUN, "--checkpoint-freq", "200"]) == 75
    error = one_error_line(capsys.readouterr().err)
    match = re.search(FULL_LINE, error)
    assert match and match["path"] == str(ONE_FOLDER / f"{target}.tmp"), error
    kept = {
        "done.json": "kept 0 finished runs and the last complete checkpoint of 1 unfinished run; ",
        "spec.json": ZERO_KEPT,
    }[target]
    assert f"stopped the workers; {kept}" in error, error
    assert not list(tmp_path.rglob("*.tmp")) and not list(tmp_path.rglob(DONE))
    if target == "done.json":
        assert (ONE_FOLDER / "zoo" / "sac_t4" / "Pendulum-v1_1" / "evaluations.npz").is_file()  # the zoo had finished
    else:
        assert not (ONE_FOLDER / "train.log").exists()  # stopped before the zoo started


def test_a_checkpoint_written_to_a_full_device_never_replaces_the_previous_one(tmp_path, monkeypatch, capsys):
    """
    The checkpoint callback on its own, each write of a checkpoint failing in turn (the model, the replay buffer,
    ``latest.json``): the previous checkpoint stays the newest, complete, and nothing of the new one is left; the
    process exits with status 75 after one line. Any other error is raised as it is.
    """
    import errno

    from stable_baselines3.common.env_util import make_vec_env

    from sb3_t4 import SACMultiStep
    from sb3_t4.experiments import checkpoints
    from sb3_t4.experiments.checkpoints import RunCheckpoints, read_checkpoint, write_json

    monkeypatch.chdir(tmp_path)
    model = SACMultiStep(
        "MlpPolicy",
        make_vec_env("Pendulum-v1", seed=0),
        learning_starts=50,
        buffer_size=500,
        batch_size=16,
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
    )
    callback = RunCheckpoints(every=100, segment="Pendulum-v1_1", started=0.0)
    model.learn(150, callback=callback)
    assert read_checkpoint(tmp_path)["steps"] == 100
    listing = sorted(p.relative_to(tmp_path).as_posix() for p in (tmp_path / "checkpoint").rglob("*"))
    saved = {name: (tmp_path / name).read_bytes() for name in listing if (tmp_path / name).is_file()}

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    real_write_json = checkpoints.write_json
    for name, target, attribute in (
        ("the model", model, "save"),
        ("the replay buffer", model, "save_replay_buffer"),
        ("latest.json", checkpoints, "write_json"),
    ):
        with monkeypatch.context() as patch:
            patch.setattr(target, attribute, full)
            with pytest.raises(SystemExit) as exit_:
                callback.save(200)
        assert exit_.value.code == 75, name
        line = capsys.readouterr().err
        assert re.fullmatch(
            rf"the checkpoint of step 200 not written: {FULL_LINE}; the checkpoint of step 100 is kept\n", line
        )
        assert sorted(p.relative_to(tmp_path).as_posix() for p in (tmp_path / "checkpoint").rglob("*")) == listing, name
        assert all((tmp_path / name).read_bytes() == content for name, content in saved.items()), name
        assert read_checkpoint(tmp_path)["steps"] == 100
    assert checkpoints.write_json is real_write_json

    with monkeypatch.context() as patch, pytest.raises(PermissionError):
        patch.setattr(model, "save", lambda *_: (_ for _ in ()).throw(PermissionError(errno.EACCES, "denied")))
        callback.save(200)
    callback.save(200)  # with room: the new one replaces the old one
    assert read_checkpoint(tmp_path)["steps"] == 200
    assert sorted(p.name for p in (tmp_path / "checkpoint").iterdir()) == ["latest.json", "step_200"]

    path = tmp_path / "record.json"
    write_json(path, {"a": 1})
    with monkeypatch.context() as patch, pytest.raises(OSError, match="No space left"):
        patch.setattr(checkpoints.json, "dump", full)
        write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1} and not path.with_name("record.json.tmp").exists()


def test_pack_unpack_and_analyze_on_a_full_device_say_so_in_one_line(tmp_path, monkeypatch, capsys):
    """The device is full at the first file each command writes: one line naming it and how much is free, exit status
    75; ``pack`` leaves no archive, half-written or whole."""
    import builtins

    real = builtins.open
    fake_run(tmp_path / "logs", "a", "sac", "Hopper-v5", 0, returns_of([0.1, 0.2, 0.3, 0.4], HOPPER))

    def full_under(folder: Path):
        def opener(path, mode="r", *args, **kwargs):
            if isinstance(path, str | os.PathLike) and any(flag in mode for flag in "wax+"):
                if folder in Path(os.path.abspath(path)).parents:
                    handle = real(path, mode, *args, **kwargs)
                    handle.close()
                    raise OSError(28, "No space left on device", str(path))
            return real(path, mode, *args, **kwargs)

        return opener

    out = tmp_path / "packed"
    out.mkdir()
    cases = [
        (["pack", "--log-dir", str(tmp_path / "logs"), "--out", str(out / "runs.tar.gz")], out, "no archive written"),
        (
            ["analyze", "--log-dir", str(tmp_path / "logs"), "--out", str(tmp_path / "report"), "--reps", "50"],
            tmp_path / "report",
            f"the report in {tmp_path / 'report'} is incomplete",
        ),
    ]
    for argv, folder, what in cases:
        with monkeypatch.context() as patch:
            patch.setattr(builtins, "open", full_under(folder))
            assert experiments_main(argv) == 75, argv
        error = one_error_line(capsys.readouterr().err)
        match = re.search(FULL_LINE, error)
        assert match and folder in Path(match["path"]).parents, error
        assert error.startswith(f"python -m sb3_t4.experiments {argv[0]}: error: ") and f": {what}; " in error, error
        assert error.endswith("the same command works once there is room"), error
    assert list(out.iterdir()) == []

    assert experiments_main(cases[0][0]) == 0
    capsys.readouterr()
    moved = tmp_path / "moved"
    with monkeypatch.context() as patch:
        patch.setattr(builtins, "open", full_under(moved))
        assert experiments_main(["unpack", str(out / "runs.tar.gz"), "--log-dir", str(moved)]) == 75
    error = one_error_line(capsys.readouterr().err)
    assert re.search(FULL_LINE, error) and "the runs unpacked before it are in place, the others were not" in error
    assert "damaged" not in error and not list(moved.rglob("*unpacking*"))  # the full device, not the archive, named


def test_a_remote_worker_reports_a_full_device_to_its_driver(tmp_path, monkeypatch):
    """What a Ray task or a Slurm job runs (``execute_run``): a full device in its zoo process, or in its own first
    write, comes back as a failed run naming the device, which the driver's outcome carries (and stops the grid on);
    the worker's run lock is released either way."""
    import platform

    from sb3_t4.experiments import checkpoints
    from sb3_t4.experiments.backends.core import remote_outcome
    from sb3_t4.experiments.runner import execute_run

    (spec,) = plan(
        presets.get_preset("quick").select(
            variants=["sac_t4"],
            envs=["Pendulum-v1"],
            seeds=[0],
            steps=400,
            eval_freq=200,
            eval_episodes=1,
            params=[("policy_kwargs", "dict(net_arch=[16])"), ("learning_starts", "100")],
        )
    )
    folder = spec.folder(tmp_path)
    env = full_env("*/zoo/*/evaluations.npz")
    hook = {key: env[key] for key in ("PYTHONPATH", "SB3_T4_TEST_ENOSPC")}
    result = execute_run(spec, folder, hook)
    assert not result.ok and result.returncode == 1 and re.fullmatch(FULL_LINE, result.disk_full), result
    outcome = remote_outcome(spec, result, folder)
    assert outcome.disk_full == result.disk_full and not outcome.ok
    assert outcome.status == f"FAILED ({result.disk_full} on {platform.node()}, see {folder / 'train.log'})"
    assert not (folder.parent / f".{folder.name}.lock").exists()

    real = open

    def full(path, mode="r", *args, **kwargs):
        if "w" in mode and Path(path).name == "spec.json.tmp":
            raise OSError(28, "No space left on device", str(path))
        return real(path, mode, *args, **kwargs)

    monkeypatch.setattr(checkpoints, "open", full, raising=False)
    result = execute_run(spec, folder, {})
    assert (result.ok, result.returncode) == (False, 75) and re.fullmatch(FULL_LINE, result.disk_full), result
    assert result.disk_full.startswith(f"the device holding {folder / 'spec.json.tmp'} is full")
    assert not (folder.parent / f".{folder.name}.lock").exists() and not (folder / "train.log").exists()
