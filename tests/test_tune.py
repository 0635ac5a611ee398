"""
Tuning studies: the trace-only search space (``SB3_T4_SEARCH_SPACE=trace``, ``tune --search-space trace``), the
packaged configuration enqueued first, and the trials of dead workers (the worker tag and heartbeat of
:mod:`sb3_t4.zoo.trials`, what a resumed or a second driver does with them), on the storages the docs name (an
in-memory study, Optuna's journal file and SQLite; PostgreSQL goes through the same ``RDBStorage`` as SQLite).

The driver tests are real: ``python -m sb3_t4.experiments tune`` with zoo workers on tiny Pendulum-v1 trials, a driver
killed with SIGKILL mid-trial, and two drivers on one study.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
import yaml
from conftest import wait_until

import sb3_t4.zoo
from sb3_t4.experiments.runner import single_thread_env
from sb3_t4.zoo import samplers, trials
from sb3_t4.zoo.samplers import (
    N_STEPS_BACKBONES,
    N_STEPS_RANGE,
    SEARCH_SPACE_VARIABLE,
    TRACE_CAP_LENGTH_RANGE,
    packaged_trace_params,
)

ENV = single_thread_env(SB3_T4_TRIAL_HEARTBEAT="0.5")
TINY = ["learning_starts:100", "policy_kwargs:dict(net_arch=[16])", "buffer_size:2000"]


def zoo_samplers():
    sb3_t4.zoo.register()
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    return HYPERPARAMS_SAMPLER, HYPERPARAMS_CONVERTER


ZOO_ARGS = {"using_her_replay_buffer": False, "her_kwargs": {}}


# ---------------------------------------------------------------------------------- the trace-only search space


@pytest.mark.parametrize(
    "algo, names",
    [
        ("sac_t4", {"cap_length", "lambda_", "disagreement"}),
        ("sac_pql", {"cap_length", "lambda_"}),
        ("sac_nstep", {"cap_length"}),
        ("td3_t4", {"cap_length", "lambda_", "disagreement"}),
        ("tqc_retrace", {"cap_length", "lambda_"}),
        ("dqn_t4", {"cap_length", "lambda_", "disagreement"}),
        ("sac", {"n_steps"}),
        ("td3", {"n_steps"}),
        ("tqc", {"n_steps"}),
        ("crossq_t4", {"cap_length", "lambda_", "disagreement"}),
        ("crossq", {"n_steps"}),
    ],
)
def test_trace_space_draws_the_trace_parameters_only(monkeypatch, algo, names):
    sampler, converter = zoo_samplers()
    monkeypatch.setenv(SEARCH_SPACE_VARIABLE, "trace")
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = set()
    for _ in range(40):
        trial = study.ask()
        hyperparams = sampler[algo](trial, 1, 1, ZOO_ARGS)
        assert set(trial.params) == names
        low, high = N_STEPS_RANGE if algo in N_STEPS_BACKBONES else TRACE_CAP_LENGTH_RANGE
        length = trial.params.get("n_steps", trial.params.get("cap_length"))
        assert low <= length <= high
        seen.add(length)
        # what the zoo merges into the YAML's hyperparameters, and what --trial-id replays: the same values
        assert converter[algo](dict(trial.params)) == hyperparams
        study.tell(trial, 0.0)
    assert min(seen) <= 3 and max(seen) >= 18  # the whole range is reached, K = 1 and K = 20 included in principle


def test_full_space_is_the_zoos_sampler_plus_the_trace_parameters(monkeypatch):
    sampler, _ = zoo_samplers()
    from rl_zoo3.hyperparams_opt import sample_sac_params

    monkeypatch.delenv(SEARCH_SPACE_VARIABLE, raising=False)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=3))
    trial = study.ask()
    sampler["sac"](trial, 1, 1, ZOO_ARGS)
    reference = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=3)).ask()
    sample_sac_params(reference, 1, 1, ZOO_ARGS)
    assert trial.params == reference.params and "n_steps" not in trial.params  # the zoo's own SAC, unchanged
    trial = study.ask()
    sampler["sac_t4"](trial, 1, 1, ZOO_ARGS)
    assert {"learning_rate", "cap_length", "lambda_", "disagreement"} <= set(trial.params)
    assert 2 <= trial.params["cap_length"] <= 10


def test_a_bad_search_space_is_a_clear_error(monkeypatch):
    monkeypatch.setenv(SEARCH_SPACE_VARIABLE, "everything")
    with pytest.raises(ValueError, match="SB3_T4_SEARCH_SPACE must be one of full, trace"):
        samplers.search_space()


def test_packaged_trace_params_are_the_yaml_values(tmp_path):
    with open(sb3_t4.zoo.hyperparams_path("sac_t4")) as file:
        entry = yaml.safe_load(file)["Walker2d-v5"]
    assert packaged_trace_params("sac_t4", "Walker2d-v5") == {
        "cap_length": entry["cap_length"],
        "lambda_": entry["lambda_"],
        "disagreement": "paper",  # the YAML leaves T4's option to its default
    }
    assert packaged_trace_params("sac_nstep", "Walker2d-v5") == {"cap_length": entry["cap_length"]}
    assert packaged_trace_params("sac", "Walker2d-v5") == {"n_steps": 1}  # SB3's default: the YAML sets none
    assert packaged_trace_params("sac_t4", "NoSuchEnv-v0")["cap_length"] == 5  # the YAML's default entry
    with pytest.raises(ValueError, match="no packaged configuration for 'ppo'"):
        packaged_trace_params("ppo", "Walker2d-v5")


def test_the_n_steps_baselines_are_the_registrys():
    """The backbones whose zoo algorithm the trace-only space tunes by ``n_steps``: the registry's, CrossQ among them."""
    from sb3_t4.algorithms.backbones import BACKBONES

    assert N_STEPS_BACKBONES == ("sac", "td3", "tqc", "crossq")
    assert set(N_STEPS_BACKBONES) == {name for name, row in BACKBONES.items() if row.n_steps_baseline}
    assert packaged_trace_params("crossq", "Walker2d-v5") == {"n_steps": 1}


def test_register_twice_wraps_the_zoos_samplers_once():
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params, sample_sac_params

    sampler, converter = zoo_samplers()
    sb3_t4.zoo.register()
    sb3_t4.zoo.register()
    # one heartbeat wrapper around one n_steps wrapper around the zoo's own function: no wrapper of a wrapper
    assert sampler["sac"]._sb3_t4_watched._sb3_t4_zoo_sampler is sample_sac_params
    assert converter["sac"]._sb3_t4_zoo_converter is convert_offpolicy_params
    assert not hasattr(sampler["sac_t4"]._sb3_t4_watched, "_sb3_t4_watched")


# ---------------------------------------------------------------------------------- dead workers' trials


def storage_of(kind: str, tmp_path: Path):
    if kind == "memory":
        return None
    if kind == "journal":
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(str(tmp_path / "study.log")))
    return f"sqlite:///{tmp_path / 'study.db'}"


def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def running_trial(study, params: dict, worker: dict | None, beat: float | None = None, **attrs):
    study.enqueue_trial(params)
    trial = study.ask()
    for key in params:
        trial.suggest_float(key, 0, 1)  # as a sampler's suggestion stores it
    if worker is not None:
        trial.set_user_attr(trials.WORKER_ATTR, worker)
    if beat is not None:
        trial.set_user_attr(trials.HEARTBEAT_ATTR, beat)
    for key, value in attrs.items():
        trial.set_user_attr(key, value)
    return trial.number


@pytest.mark.parametrize("kind", ["memory", "journal", "sqlite"])
def test_fail_dead_trials_judges_each_running_trial(tmp_path, kind):
    study = optuna.create_study(storage=storage_of(kind, tmp_path), study_name="s", direction="maximize")
    here = trials.worker_identity()
    now = time.time()
    gone = running_trial(study, {"x": 0.1}, {**here, "pid": dead_pid()}, now, sb3_t4_packaged=True)
    reused = running_trial(study, {"x": 0.2}, {**here, "process_start": "1"}, now)  # this pid, another start time
    live = running_trial(study, {"x": 0.3}, here, now - 3600)  # an old beat does not matter on this machine
    far = {**here, "machine": "another host|boot|ns", "host": "another", "interval": 1.0}
    fresh = running_trial(study, {"x": 0.4}, far, now - 2)
    stale = running_trial(study, {"x": 0.5}, far, now - 60)
    untagged = running_trial(study, {"x": 0.6}, None)
    failed = dict(trials.fail_dead_trials(study, now=now))
    assert set(failed) == {gone, reused, stale}
    assert "is gone" in failed[gone] and "another process" in failed[reused] and "not beaten for 60 s" in failed[stale]
    state = {trial.number: trial.state for trial in study.get_trials()}
    running = optuna.trial.TrialState.RUNNING
    assert state[live] == state[fresh] == state[untagged] == running
    assert state[gone] == state[reused] == state[stale] == optuna.trial.TrialState.FAIL
    waiting = study.get_trials(states=(optuna.trial.TrialState.WAITING,))
    assert sorted(t.user_attrs[trials.RERUN_ATTR] for t in waiting) == sorted([gone, reused, stale])
    rerun = next(t for t in waiting if t.user_attrs[trials.RERUN_ATTR] == gone)
    assert rerun.system_attrs["fixed_params"] == {"x": 0.1} and rerun.user_attrs["sb3_t4_packaged"] is True
    assert trials.fail_dead_trials(study, now=now) == []  # nothing twice


def test_a_trial_that_keeps_dying_is_rerun_at_most_twice():
    study = optuna.create_study()
    worker = {**trials.worker_identity(), "pid": dead_pid()}
    running_trial(study, {"x": 0.5}, worker, time.time(), sb3_t4_reruns=trials.MAX_RERUNS)
    assert len(trials.fail_dead_trials(study)) == 1
    assert study.get_trials(states=(optuna.trial.TrialState.WAITING,)) == []


def test_a_worker_tags_its_trial_and_beats_until_it_ends(monkeypatch, tmp_path):
    monkeypatch.setenv(trials.HEARTBEAT_VARIABLE, "0.05")
    study = optuna.create_study(storage=storage_of("journal", tmp_path), study_name="s")
    trial = study.ask()
    trials.watch_trial(trial)
    first = study.get_trials()[0].user_attrs[trials.HEARTBEAT_ATTR]
    time.sleep(0.5)
    later = study.get_trials()[0].user_attrs[trials.HEARTBEAT_ATTR]
    assert later > first and study.get_trials()[0].user_attrs[trials.WORKER_ATTR]["pid"] == os.getpid()
    assert trials.trial_liveness(study.get_trials()[0])[0] is True
    study.tell(trial, 1.0)
    time.sleep(0.3)  # the thread sees the finished trial and stops: no error, no write after the end
    assert study.get_trials()[0].state == optuna.trial.TrialState.COMPLETE
    trials.watch_trial(optuna.trial.FixedTrial({}))  # a trial without storage: nothing to tag


# ---------------------------------------------------------------------------------- the driver


def tune_args(log_dir: Path, *extra: str) -> list[str]:
    args = ["-m", "sb3_t4.experiments", "tune", "--env", "Pendulum-v1", "--eval-episodes", "1"]
    args += ["--log-dir", str(log_dir), "--progress-interval", "1", "--pruner", "none", *extra]
    return [sys.executable, *args]


def load(storage: Path, name: str):
    from optuna.storages.journal import JournalFileBackend

    return optuna.load_study(study_name=name, storage=optuna.storages.JournalStorage(JournalFileBackend(str(storage))))


def states(study) -> dict[str, int]:
    counts: dict[str, int] = {}
    for trial in study.get_trials():
        if "placeholder" not in trial.user_attrs:
            counts[trial.state.name] = counts.get(trial.state.name, 0) + 1
    return counts


def test_tune_trace_space_runs_the_packaged_configuration_first(tmp_path):
    command = tune_args(tmp_path / "tune", "--algo", "sac", "--search-space", "trace", "--n-trials", "2", "--steps", "300")
    result = subprocess.run([*command, "--params", *TINY], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "enqueued the packaged configuration first: n_steps=1" in result.stdout
    study = load(tmp_path / "tune" / "sac-Pendulum-v1" / "study.log", "sac-Pendulum-v1")
    first = study.trials[1]
    assert first.params == {"n_steps": 1} and first.user_attrs["sb3_t4_packaged"] is True
    assert all(set(trial.params) == {"n_steps"} for trial in study.trials[1:])
    worker = (tmp_path / "tune" / "sac-Pendulum-v1" / "worker_0" / "train.log").read_text().splitlines()[0]
    conf = tmp_path / "tune" / "sac-Pendulum-v1" / "baseline.yml"
    assert f"-conf {conf}" in worker  # the zoo's SAC reads sac_t4.yml's entry without the trace keys
    entry = yaml.safe_load(conf.read_text())["Pendulum-v1"]
    assert "cap_length" not in entry and entry["learning_rate"] == 1e-3
    assert "study sac-Pendulum-v1 now: 2 complete, 0 pruned, 0 running, 0 fail" in result.stdout
    assert f"-conf {conf}" in result.stdout.split("retrain it: ")[1]
    again = subprocess.run(  # resumed: the packaged configuration is not enqueued twice
        [*command, "--params", *TINY, "--max-total-trials", "2"],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode == 0 and "enqueued" not in again.stdout, again.stdout + again.stderr
    assert states(load(tmp_path / "tune" / "sac-Pendulum-v1" / "study.log", "sac-Pendulum-v1")) == {"COMPLETE": 2}


def test_a_resumed_study_gets_sampler_seeds_no_earlier_start_used(tmp_path):
    """A TPE or random sampler seeded again replays its draws: the second start of a study must not repeat the first's
    random trial (with the seeds of the first start it draws the same lambda_ to the last digit)."""
    command = tune_args(tmp_path / "tune", "--algo", "sac_t4", "--search-space", "trace", "--sampler", "random")
    command += ["--steps", "300", "--params", *TINY]
    first = subprocess.run([*command, "--n-trials", "2"], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr
    again = subprocess.run([*command, "--n-trials", "1"], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    study = load(tmp_path / "tune" / "sac_t4-Pendulum-v1" / "study.log", "sac_t4-Pendulum-v1")
    drawn = [trial for trial in study.trials[1:] if "sb3_t4_packaged" not in trial.user_attrs]
    assert len(drawn) == 2 and all(trial.state == optuna.trial.TrialState.COMPLETE for trial in drawn)
    assert drawn[0].params["lambda_"] != drawn[1].params["lambda_"]
    assert "seeds 1..1," in first.stdout and "seeds 2..2," in again.stdout


def test_worker_seeds_hand_out_each_seed_once():
    from sb3_t4.experiments import tune

    study = optuna.create_study(direction="maximize")
    study.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL, user_attrs={tune.PLACEHOLDER: "0"}))
    assert tune.worker_seeds(study, 1, 2) == [1, 2]  # a new study: the seeds the option names
    assert tune.worker_seeds(study, 1, 3) == [3, 4, 5]  # the same --seed again: the next ones
    assert tune.worker_seeds(study, 10, 1) == [10]  # a driver given another --seed keeps it
    assert tune.worker_seeds(study, 4, 2) == [6, 7]
    assert tune.worker_seeds(study, 1, 2) == [8, 9]
    assert study.user_attrs[tune.SEEDS_USED] == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    legacy = optuna.create_study(direction="maximize")  # started before the seeds were kept: one per trial it holds
    legacy.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL, user_attrs={tune.PLACEHOLDER: "0"}))
    for value in range(5):
        legacy.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.COMPLETE, value=float(value)))
    assert tune.worker_seeds(legacy, 1, 2) == [6, 7] and tune.worker_seeds(legacy, 1, 2) == [8, 9]


def tagged_running(storage: Path, name: str) -> int:
    if not storage.exists():
        return 0
    try:
        study = load(storage, name)
    except Exception:
        return 0
    return sum(
        trial.state == optuna.trial.TrialState.RUNNING and trials.WORKER_ATTR in trial.user_attrs for trial in study.trials
    )


def test_a_killed_study_resumes_to_the_asked_number_of_complete_trials(tmp_path):
    storage = tmp_path / "tune" / "sac_t4-Pendulum-v1" / "study.log"
    # the trace-only space keeps every trial at the tiny networks of TINY (the full space would draw the zoo's sizes)
    command = tune_args(tmp_path / "tune", "--algo", "sac_t4", "--workers", "2", "--n-trials", "2", "--steps", "1500")
    command += ["--search-space", "trace"]
    command += ["--max-total-trials", "4", "--params", *TINY]
    driver = subprocess.Popen(command, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_until(lambda: tagged_running(storage, "sac_t4-Pendulum-v1") == 2, "two running trials")
    finally:
        driver.kill()  # SIGKILL: its workers die with it (parent death signal)
        driver.wait()
    wait_until(
        lambda: "sb3_t4" not in subprocess.run(["pgrep", "-af", str(storage)], capture_output=True, text=True).stdout,
        "the workers to die",
        timeout=30,
    )
    before = states(load(storage, "sac_t4-Pendulum-v1"))
    assert before.get("RUNNING") == 2, before
    result = subprocess.run(command, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("was RUNNING but its worker") == 2 and "is gone" in result.stdout
    study = load(storage, "sac_t4-Pendulum-v1")
    after = states(study)
    assert after.get("COMPLETE") == 4 and "RUNNING" not in after and after.get("FAIL") == 2, after
    complete = after["COMPLETE"]
    assert f"now: {complete} complete, 0 pruned, 0 running, 2 fail" in result.stdout  # the summary is the storage's
    assert "before" in result.stdout.split("marked FAIL")[-1]  # the dead trials were failed before anything was counted
    reruns = [trial for trial in study.trials if trials.RERUN_ATTR in trial.user_attrs]
    assert len(reruns) == 2 and all(trial.state == optuna.trial.TrialState.COMPLETE for trial in reruns)


def test_two_drivers_on_one_study_leave_each_others_live_trials_alone(tmp_path):
    storage = tmp_path / "study.log"
    common = ["--algo", "sac_t4", "--n-trials", "1", "--steps", "1500", "--storage", str(storage), "--study-name", "s"]
    first = subprocess.Popen(
        [*tune_args(tmp_path / "a", *common), "--params", *TINY],
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        wait_until(lambda: tagged_running(storage, "s") == 1, "the first driver's trial")
        second = subprocess.run(
            [*tune_args(tmp_path / "b", *common, "--seed", "5"), "--params", *TINY],
            cwd=tmp_path,
            env=ENV,
            capture_output=True,
            text=True,
            timeout=600,
        )
        output, _ = first.communicate(timeout=600)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0 and second.returncode == 0, output + second.stdout + second.stderr
    assert "marked FAIL" not in output + second.stdout
    assert states(load(storage, "s")) == {"COMPLETE": 2}


@pytest.mark.parametrize("backend", ["slurm", pytest.param("ray", marks=pytest.mark.slow)])
def test_a_resumed_study_on_a_cluster_backend_fails_the_dead_trial_first_and_reruns_it(tmp_path, backend):
    """A study holding a RUNNING trial of a dead worker (as a stopped cluster study leaves it), resumed on Slurm
    (submitit's local executor, the code path of a cluster without sbatch) or a local Ray instance: the trial is failed
    before the workers start, its parameters run again on the cluster's workers, which tag their trials, and the summary
    is the storage's."""
    from sb3_t4.experiments.tune import create_study

    storage = tmp_path / "study.log"
    study = create_study(str(storage), "s")
    study.enqueue_trial({"cap_length": 3, "lambda_": 0.5, "disagreement": "paper"})
    dead = study.ask()
    dead.suggest_int("cap_length", *TRACE_CAP_LENGTH_RANGE)
    dead.suggest_float("lambda_", 0.0, 1.0)
    dead.suggest_categorical("disagreement", ["paper", "coupling"])
    dead.set_user_attr(trials.WORKER_ATTR, {**trials.worker_identity(), "pid": dead_pid()})
    command = tune_args(tmp_path / "tune", "--algo", "sac_t4", "--search-space", "trace", "--n-trials", "2")
    command += ["--steps", "300", "--storage", str(storage), "--study-name", "s", "--backend", backend]
    if backend == "slurm":
        command += ["--slurm-cluster", "local", "--slurm-folder", str(tmp_path / "submitit" / "%j"), "--slurm-time", "0:30:00"]
    result = subprocess.run([*command, "--params", *TINY], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    failed = next(i for i, line in enumerate(lines) if f"trial {dead.number} was RUNNING but its worker" in line)
    assert failed < next(i for i, line in enumerate(lines) if " before; " in line)
    after = load(storage, "s")
    assert states(after) == {"FAIL": 1, "COMPLETE": 2}  # the dead one; its rerun and the packaged one (2 trials asked)
    rerun = next(trial for trial in after.trials if trial.user_attrs.get(trials.RERUN_ATTR) == dead.number)
    assert rerun.state == optuna.trial.TrialState.COMPLETE and rerun.params == dead.params
    assert all(trials.WORKER_ATTR in t.user_attrs for t in after.trials if t.state == optuna.trial.TrialState.COMPLETE)
    assert any(trial.user_attrs.get("sb3_t4_packaged") for trial in after.trials if trial.state.name == "COMPLETE")
    assert "now: 2 complete, 0 pruned, 0 running, 1 fail" in result.stdout
