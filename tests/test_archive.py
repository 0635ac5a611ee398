"""``pack`` / ``unpack``: a preset's runs, with the checkpoints of the unfinished ones, carried to another log dir."""

from __future__ import annotations

import io
import json
import pickle
import tarfile

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

from sb3_t4.buffers import SequenceReplayBuffer
from sb3_t4.experiments.__main__ import main as experiments_main
from sb3_t4.experiments.archive import COMPACT, _archived_progress, _progress, compact_buffer, expand_buffer, pack, unpack
from sb3_t4.experiments.checkpoints import read_checkpoint

BOX = gym.spaces.Box(-1.0, 1.0, (5,), dtype=np.float64)
ACTIONS = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def filled(buffer, steps: int, seed: int = 0):
    """``steps`` transitions per env, as a rollout stores them: the next observation is the next slot's observation
    except where an episode ends (then a reset observation follows), with a few signed zeros and NaNs in the data."""
    rng = np.random.default_rng(seed)
    n_envs = buffer.n_envs
    dict_obs = isinstance(buffer.observation_space, gym.spaces.Dict)

    def draw():
        if dict_obs:
            return {k: rng.normal(size=(n_envs, *s.shape)).astype(s.dtype) for k, s in buffer.observation_space.spaces.items()}
        obs = rng.normal(size=(n_envs, *BOX.shape))
        obs[rng.random(obs.shape) < 0.05] = -0.0
        return obs

    obs = draw()
    for _ in range(steps):
        next_obs = draw()
        done = rng.random(n_envs) < 0.1
        infos = [{"TimeLimit.truncated": bool(rng.random() < 0.5)} for _ in range(n_envs)]
        action = rng.normal(size=(n_envs, *ACTIONS.shape)).astype(np.float32)
        reward = rng.normal(size=n_envs)
        if isinstance(buffer, SequenceReplayBuffer):
            log_prob = rng.normal(size=n_envs)
            log_prob[rng.random(n_envs) < 0.1] = np.nan
            buffer.add(obs, next_obs, action, reward, done, infos, log_prob=log_prob)
        else:
            buffer.add(obs, next_obs, action, reward, done, infos)
        reset = draw()
        if dict_obs:
            obs = {k: np.where(done.reshape(-1, *[1] * (v.ndim - 1)), reset[k], v) for k, v in next_obs.items()}
        else:
            obs = np.where(done[:, None], reset, next_obs)
    return buffer


def assert_same(a, b) -> None:
    """The same buffer, bit for bit (arrays by their bytes, the rest by value)."""
    assert type(a) is type(b) and vars(a).keys() == vars(b).keys()
    for name, value in vars(a).items():
        other = vars(b)[name]
        if isinstance(value, np.ndarray):
            assert value.dtype == other.dtype and value.shape == other.shape, name
            assert value.tobytes() == other.tobytes(), name
        elif isinstance(value, dict) and value and all(isinstance(v, np.ndarray) for v in value.values()):
            assert value.keys() == other.keys()
            for key in value:
                assert value[key].tobytes() == other[key].tobytes(), (name, key)
        elif isinstance(value, gym.spaces.Space):
            assert value == other, name
        else:
            assert value == other or str(value) == str(other), name


def round_trip(buffer):
    data = io.BytesIO()
    np.savez(data, **compact_buffer(buffer))
    size = data.tell()
    data.seek(0)
    with np.load(data) as arrays:
        return expand_buffer(dict(arrays)), size


@pytest.mark.parametrize(
    "make, steps",
    [
        (lambda: ReplayBuffer(200, BOX, ACTIONS), 0),
        (lambda: ReplayBuffer(200, BOX, ACTIONS), 1),
        (lambda: ReplayBuffer(200, BOX, ACTIONS), 77),
        (lambda: ReplayBuffer(200, BOX, ACTIONS), 450),  # full, the write head part-way through the slots
        (lambda: ReplayBuffer(200, BOX, ACTIONS, optimize_memory_usage=True, handle_timeout_termination=False), 90),
        (lambda: SequenceReplayBuffer(400, BOX, ACTIONS, n_envs=2, segment_length=5), 60),
        (lambda: SequenceReplayBuffer(400, BOX, ACTIONS, n_envs=2, segment_length=5), 333),
        (lambda: DictReplayBuffer(200, gym.spaces.Dict({"x": BOX, "y": ACTIONS}), ACTIONS, n_envs=2), 70),
    ],
)
def test_a_compact_buffer_is_the_same_buffer_again(make, steps):
    buffer = filled(make(), steps)
    back, _ = round_trip(buffer)
    assert_same(buffer, back)


def test_a_compact_buffer_keeps_a_next_observation_only_where_it_is_not_the_next_slots_one():
    buffer = filled(ReplayBuffer(1000, BOX, ACTIONS), 600)
    arrays = compact_buffer(buffer)
    kept = ~arrays["next_observations:same"][:, 0]
    # The rows kept: the ends of episodes (a reset observation follows) and the newest slot.
    ends = np.flatnonzero(buffer.dones[:600, 0])
    assert set(np.flatnonzero(kept)) == set(ends) | {599}
    assert "next_observations" not in arrays and arrays["observations"].shape == (600, 1, 5)
    assert arrays["observations:fill"].shape == (1, 1, 5) and not arrays["observations:fill"].any()
    # A buffer of 1e4 slots holding 600 transitions: the pickle has every slot, the compact form what was stored.
    large = filled(ReplayBuffer(10_000, BOX, ACTIONS), 600)
    data = io.BytesIO()
    np.savez(data, **compact_buffer(large))
    assert data.tell() < len(pickle.dumps(large)) / 10


def run_folder(log_dir, name, *, done=False, checkpoint=None, steps=0):
    """A run folder as the runner leaves it: finished (``done.json``, model zips beside), unfinished with a checkpoint
    at ``checkpoint`` steps (an older one and a half-written one beside it), or unfinished without one."""
    folder = log_dir / "preset" / name / "Env-v0" / "seed_0"
    zoo = folder / "zoo" / "sac_t4" / "Env-v0_1"
    zoo.mkdir(parents=True)
    (folder / "spec.json").write_text(json.dumps({"variant": name}))
    (folder / "train.log").write_text("training\n")
    (zoo / "evaluations.npz").write_bytes(b"evaluations")
    (zoo / "best_model.zip").write_bytes(b"a model the analysis never reads")
    if done:
        (folder / "done.json").write_text(json.dumps({"variant": name}))
    if checkpoint is not None:
        for step in (checkpoint - 100, checkpoint):
            (folder / "checkpoint" / f"step_{step}").mkdir(parents=True)
            (folder / "checkpoint" / f"step_{step}" / "model.zip").write_bytes(f"model at {step}".encode())
        save_to_pkl(
            folder / "checkpoint" / f"step_{checkpoint}" / "replay_buffer.pkl", filled(ReplayBuffer(5000, BOX, ACTIONS), steps)
        )
        (folder / "checkpoint" / "step_9999.tmp").mkdir()
        (folder / "checkpoint" / "step_9999.tmp" / "model.zip").write_bytes(b"half written")
        latest = {"steps": checkpoint, "model": f"step_{checkpoint}/model.zip", "wall_time_s": 1.0, "segments": []}
        (folder / "checkpoint" / "latest.json").write_text(json.dumps(latest))
    return folder


def test_pack_carries_finished_runs_and_the_newest_checkpoint_of_the_others(tmp_path):
    logs = tmp_path / "logs"
    run_folder(logs, "finished", done=True)
    resumed = run_folder(logs, "resumed", checkpoint=300, steps=300)
    run_folder(logs, "fresh")
    (run_folder(logs, "older") / "spec.json").unlink()  # a run of a runner before spec.json: found by its train.log
    packed = pack(logs, tmp_path / "runs.tar.gz")
    assert packed == {
        "finished": ["preset/finished/Env-v0/seed_0"],
        "checkpoint": ["preset/resumed/Env-v0/seed_0"],
        "left_out": ["preset/fresh/Env-v0/seed_0", "preset/older/Env-v0/seed_0"],
    }
    with tarfile.open(tmp_path / "runs.tar.gz") as tar:
        names = set(tar.getnames())
    assert "preset/finished/Env-v0/seed_0/done.json" in names
    assert not any(name.endswith(".zip") and "/checkpoint/" not in name for name in names)  # no model zips but
    assert "preset/resumed/Env-v0/seed_0/checkpoint/step_300/model.zip" in names  # the checkpoint's
    assert f"preset/resumed/Env-v0/seed_0/checkpoint/step_300/{COMPACT}" in names
    assert not any(name.endswith("replay_buffer.pkl") or "step_200" in name or ".tmp" in name for name in names)
    assert not any(name.startswith("preset/fresh") for name in names)

    moved = tmp_path / "moved"
    assert unpack(tmp_path / "runs.tar.gz", moved) == {
        "unpacked": ["preset/finished/Env-v0/seed_0", "preset/resumed/Env-v0/seed_0"],
        "replaced": [],
        "kept": [],
    }
    copy = moved / "preset" / "resumed" / "Env-v0" / "seed_0"
    assert_same(
        load_from_pkl(resumed / "checkpoint" / "step_300" / "replay_buffer.pkl"),
        load_from_pkl(copy / "checkpoint" / "step_300" / "replay_buffer.pkl"),
    )
    assert not list(copy.rglob(COMPACT))
    latest = json.loads((copy / "checkpoint" / "latest.json").read_text())
    assert latest == json.loads((resumed / "checkpoint" / "latest.json").read_text())
    assert (moved / "preset" / "finished" / "Env-v0" / "seed_0" / "zoo" / "sac_t4" / "Env-v0_1" / "evaluations.npz").is_file()
    assert not list(moved.rglob("*.unpacking"))


def test_unpack_keeps_whichever_copy_of_a_run_is_further_on(tmp_path, monkeypatch):
    logs, here = tmp_path / "logs", tmp_path / "here"
    run_folder(logs, "finished", done=True)
    run_folder(logs, "ahead_there", checkpoint=400, steps=50)
    run_folder(logs, "ahead_here", checkpoint=200, steps=50)
    run_folder(logs, "same", checkpoint=200, steps=50)
    pack(logs, tmp_path / "runs.tar")
    run_folder(here, "finished", checkpoint=200, steps=50)  # restarted here, not finished yet: replaced
    run_folder(here, "ahead_there")  # from step 0 here, no checkpoint yet: replaced
    run_folder(here, "ahead_here", checkpoint=600, steps=50)  # kept
    run_folder(here, "same", checkpoint=200, steps=50)  # kept
    extracted = []
    extractfile = tarfile.TarFile.extractfile

    def recording(tar, member):
        extracted.append(getattr(member, "name", member))
        return extractfile(tar, member)

    monkeypatch.setattr(tarfile.TarFile, "extractfile", recording)
    result = unpack(tmp_path / "runs.tar", here)
    assert result == {
        "unpacked": [],
        "replaced": ["preset/ahead_there/Env-v0/seed_0", "preset/finished/Env-v0/seed_0"],
        "kept": ["preset/ahead_here/Env-v0/seed_0", "preset/same/Env-v0/seed_0"],
    }
    # A kept run is decided from the archive's latest.json alone: none of its other files is extracted.
    for run in result["kept"]:
        assert [name for name in extracted if name.startswith(run + "/")] == [f"{run}/checkpoint/latest.json"]
    assert any(name.endswith("replay_buffer.compact.npz") for name in extracted)  # the replaced runs' are
    assert not list(here.rglob("*.unpacking"))
    assert (here / "preset" / "finished" / "Env-v0" / "seed_0" / "done.json").is_file()
    assert not (here / "preset" / "finished" / "Env-v0" / "seed_0" / "checkpoint").exists()
    assert (
        json.loads((here / "preset" / "ahead_there" / "Env-v0" / "seed_0" / "checkpoint" / "latest.json").read_text())["steps"]
        == 400
    )
    assert (
        json.loads((here / "preset" / "ahead_here" / "Env-v0" / "seed_0" / "checkpoint" / "latest.json").read_text())["steps"]
        == 600
    )


@pytest.mark.parametrize(
    "latest",
    [
        {"steps": 300, "model": "step_999/model.zip"},  # its model is missing
        {"model": "step_300/model.zip"},
        {"steps": "300", "model": "step_300/model.zip"},
        {"steps": True, "model": "step_300/model.zip"},
        ["steps", 300],
        "{not json",
    ],
)
def test_a_run_is_as_far_on_in_an_archive_as_in_its_folder(tmp_path, latest):
    run = run_folder(tmp_path / "logs", "broken", checkpoint=300, steps=10)
    name = "preset/broken/Env-v0/seed_0"

    def both() -> tuple[float, float]:
        with tarfile.open(tmp_path / "runs.tar", "w") as tar:
            tar.add(run, arcname=name)
        with tarfile.open(tmp_path / "runs.tar") as tar:
            return _progress(run), _archived_progress(tar, set(tar.getnames()), name)

    assert both() == (300.0, 300.0)
    (run / "checkpoint" / "latest.json").write_text(latest if isinstance(latest, str) else json.dumps(latest))
    assert read_checkpoint(run) is None
    assert both() == (-1.0, -1.0)
    (run / "done.json").write_text("{}")  # finished: further on than any checkpoint, whatever latest.json says
    assert both() == (float("inf"), float("inf"))


def test_pack_and_unpack_refuse_what_they_cannot_carry(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"\.tar, \.tar\.gz or \.tar\.xz"):
        pack(tmp_path, tmp_path / "runs.zip")
    with pytest.raises(FileNotFoundError):
        pack(tmp_path / "nowhere", tmp_path / "runs.tar")
    assert experiments_main(["pack", "--log-dir", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r.tar")]) == 2
    assert "no log dir" in capsys.readouterr().err
    evil = tmp_path / "evil.tar"
    with tarfile.open(evil, "w") as tar:
        info = tarfile.TarInfo("../outside/done.json")
        info.size = 2
        tar.addfile(info, io.BytesIO(b"{}"))
    with pytest.raises(ValueError, match="outside its log dir"):
        unpack(evil, tmp_path / "logs")
    assert not (tmp_path / "outside").exists()
    assert experiments_main(["unpack", str(evil), "--log-dir", str(tmp_path / "logs")]) == 2


def test_the_pack_command_says_what_it_carried(tmp_path, capsys):
    logs = tmp_path / "logs"
    run_folder(logs, "finished", done=True)
    run_folder(logs, "fresh")
    assert experiments_main(["pack", "--log-dir", str(logs), "--out", str(tmp_path / "runs.tar.xz")]) == 0
    out = capsys.readouterr().out
    assert "1 finished runs, 0 unfinished runs with their newest checkpoint; left out 1" in out
    assert "left out (no checkpoint): preset/fresh/Env-v0/seed_0" in out
    assert experiments_main(["unpack", str(tmp_path / "runs.tar.xz"), "--log-dir", str(tmp_path / "new")]) == 0
    assert "1 runs unpacked, 0 replaced" in capsys.readouterr().out


def test_a_failed_pack_leaves_no_archive_behind(tmp_path):
    logs = tmp_path / "logs"
    folder = run_folder(logs, "resumed", checkpoint=300, steps=30)
    (folder / "checkpoint" / "step_300" / "replay_buffer.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="cannot read the replay buffer"):
        pack(logs, tmp_path / "runs.tar.gz")
    assert list(tmp_path.glob("runs.tar.gz*")) == []
    assert experiments_main(["pack", "--log-dir", str(logs), "--out", str(tmp_path / "runs.tar.gz")]) == 2
