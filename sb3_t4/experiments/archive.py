"""
A preset's runs carried from one machine to another: ``pack`` writes the finished runs and the newest checkpoint of
every unfinished one into one tar file, ``unpack`` puts them into a log dir, where the same ``run`` command skips the
finished runs and goes on with the others from their checkpoints.

    python -m sb3_t4.experiments pack --log-dir logs/benchmark --out runs.tar.gz
    python -m sb3_t4.experiments unpack runs.tar.gz --log-dir logs/benchmark

What goes in, per run folder (``<preset>/<variant>/<env>/seed_<seed>/``):

- a finished run (``done.json``): every file but the model zips, which the analysis and the resume never read;
- an unfinished run with a checkpoint (:mod:`sb3_t4.experiments.checkpoints`): the same, plus its newest checkpoint's
  model and its replay buffer in a compact, lossless form (:func:`compact_buffer`): only the stored transitions, and
  each next observation only where it is not the following slot's observation, which is where a pickled SB3 buffer
  spends most of its bytes (a replay buffer of 1e6 transitions pickles at its full size however few it holds);
- an unfinished run without a checkpoint is left out (the runner would start it from step 0 anyway).

``unpack`` writes ``replay_buffer.pkl`` back from the compact form, bit for bit the arrays the run saved, so that the
zoo's ``-i`` loads it as it loads any checkpoint. A run folder already in the log dir is kept as it is (it is the same
run, as far or further on) and its copy in the archive is not unpacked.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import shutil
import tarfile
import time
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from sb3_t4.experiments.checkpoints import CHECKPOINT, LATEST, checkpoint_state, read_checkpoint, run_progress

__all__ = ["compact_buffer", "expand_buffer", "pack", "unpack"]

DONE = "done.json"
BUFFER = "replay_buffer.pkl"
COMPACT = "replay_buffer.compact.npz"
_SHELL = "__shell__"
_NEXT = "next_observations"


def _slots(buffer: Any) -> int:
    return int(buffer.buffer_size if buffer.full else buffer.pos)


def _per_slot(buffer: Any) -> dict[str, np.ndarray]:
    """The buffer's arrays with one row per slot (flattened ``name/key`` for the dict observations' arrays)."""
    arrays: dict[str, np.ndarray] = {}
    for name, value in vars(buffer).items():
        if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == buffer.buffer_size:
            arrays[name] = value
        elif isinstance(value, dict) and value and all(isinstance(v, np.ndarray) for v in value.values()):
            if all(v.ndim >= 1 and v.shape[0] == buffer.buffer_size for v in value.values()):
                arrays.update({f"{name}/{key}": v for key, v in value.items()})
    return arrays


def _rows(array: np.ndarray) -> np.ndarray:
    """``array``'s bytes, one row per slot and env (``[slots, n_envs, bytes]``; ``[slots, 1, bytes]`` for a 1-d array),
    for exact comparisons (-0.0 is not 0.0, and a NaN is its own bits)."""
    array = np.ascontiguousarray(array)
    envs = array.shape[1] if array.ndim > 1 else 1
    return array.reshape(array.shape[0], envs, int(np.prod(array.shape[2:], dtype=int))).view(np.uint8)


def compact_buffer(buffer: Any) -> dict[str, np.ndarray]:
    """
    A replay buffer (SB3's ``ReplayBuffer`` or ``DictReplayBuffer``, sb3_t4's sequence buffers, or any buffer keeping
    ``buffer_size`` rows per array with ``pos`` and ``full``) as arrays for ``np.savez``, from which
    :func:`expand_buffer` makes the same buffer again, bit for bit:

    - every array with one row per slot, cut to the slots written so far (``[:pos]`` until the buffer is full);
    - the rows after them, when they all hold one value (the allocation's zeros or NaNs), as that one row;
    - ``next_observations`` only at the slots where it is not the next slot's observation of the same env (ends of
      episodes, the newest slot, and the write head of a full buffer), with the mask of those slots;
    - the rest of the buffer (spaces, sizes, flags) pickled in ``__shell__``.
    """
    n = _slots(buffer)
    arrays = _per_slot(buffer)
    out: dict[str, np.ndarray] = {}
    for name, array in arrays.items():
        observations = vars(buffer).get("observations")
        if name == _NEXT and isinstance(observations, np.ndarray) and observations.shape == array.shape and n > 0:
            same = np.zeros(array[:n].shape[:2], dtype=bool)
            same[:-1] = (_rows(array[: n - 1]) == _rows(observations[1:n])).all(axis=-1)
            out[f"{name}:same"] = same
            out[f"{name}:rows"] = array[:n][~same]
        else:
            out[name] = array[:n]
        rest = array[n:]
        if len(rest) and (_rows(rest) == _rows(rest[:1])).all():
            out[f"{name}:fill"] = rest[:1]
        elif len(rest):
            out[f"{name}:rest"] = rest
    out[_SHELL] = np.frombuffer(_shell(buffer, arrays), dtype=np.uint8)
    return out


def _shell(buffer: Any, arrays: dict[str, np.ndarray]) -> bytes:
    """The pickled buffer with its per-slot arrays replaced by their shapes and dtypes."""
    state = dict(vars(buffer))
    for name, array in arrays.items():
        attribute, _, key = name.partition("/")
        layout = (tuple(int(size) for size in array.shape), array.dtype.str)
        if key:
            if state[attribute] is vars(buffer)[attribute]:
                state[attribute] = dict(state[attribute])
            state[attribute][key] = layout
        else:
            state[attribute] = layout
    empty = object.__new__(type(buffer))
    empty.__dict__.update(state)
    return pickle.dumps(empty, protocol=pickle.HIGHEST_PROTOCOL)


def expand_buffer(arrays: dict[str, np.ndarray]) -> Any:
    """The buffer that :func:`compact_buffer` made ``arrays`` from."""
    buffer = pickle.loads(arrays[_SHELL].tobytes())
    state = vars(buffer)
    n = _slots(buffer)
    names = [name for name, value in state.items() if _is_layout(value)]
    names += [
        f"{name}/{key}"
        for name, value in state.items()
        if isinstance(value, dict)
        for key, item in value.items()
        if _is_layout(item)
    ]
    restored: dict[str, np.ndarray] = {}
    for name in names:
        attribute, _, key = name.partition("/")
        shape, dtype = state[attribute][key] if key else state[attribute]
        array = np.empty(shape, dtype=np.dtype(dtype))
        if f"{name}:fill" in arrays:
            array[n:] = arrays[f"{name}:fill"]
        elif f"{name}:rest" in arrays:
            array[n:] = arrays[f"{name}:rest"]
        restored[name] = array
    for name, array in restored.items():
        if name == _NEXT and f"{name}:same" in arrays:
            same = arrays[f"{name}:same"]
            part, observations = array[:n], restored["observations"][:n]
            part[:-1][same[:-1]] = observations[1:][same[:-1]]
            part[~same] = arrays[f"{name}:rows"]
        elif n:
            array[:n] = arrays[name]
        attribute, _, key = name.partition("/")
        if key:
            state[attribute][key] = array
        else:
            state[attribute] = array
    return buffer


def _is_layout(value: Any) -> bool:
    return (
        isinstance(value, tuple)
        and len(value) == 2
        and isinstance(value[0], tuple)
        and all(isinstance(size, int) for size in value[0])
        and isinstance(value[1], str)
    )


def _run_folders(log_dir: Path) -> Iterator[tuple[Path, str]]:
    """Every run folder under ``log_dir`` with its state: ``"finished"``, ``"checkpoint"`` or ``"unfinished"``."""
    seen: set[Path] = set()
    markers = [path for name in ("spec.json", DONE, "train.log") for path in log_dir.rglob(name)]
    for marker in sorted(markers):
        folder = marker.parent
        if folder in seen or CHECKPOINT in folder.relative_to(log_dir).parts or "zoo" in folder.relative_to(log_dir).parts:
            continue
        seen.add(folder)
        if (folder / DONE).is_file():
            yield folder, "finished"
        elif read_checkpoint(folder) is not None:
            yield folder, "checkpoint"
        else:
            yield folder, "unfinished"


def pack(log_dir: str | Path, out: str | Path) -> dict[str, list[str]]:
    """
    Write the runs under ``log_dir`` to the tar file ``out`` (compressed by its suffix: ``.tar.gz``, ``.tar.xz``, or
    none for ``.tar``); returns the run folders (relative to ``log_dir``) by state: ``finished``, ``checkpoint``
    (unfinished, packed with its newest checkpoint) and ``left_out`` (unfinished without a checkpoint).
    """
    log_dir, out = Path(log_dir), Path(out)
    if not log_dir.is_dir():
        raise FileNotFoundError(f"no log dir {log_dir}")
    mode = {".gz": "w:gz", ".xz": "w:xz", ".tar": "w"}.get(out.suffix)
    if mode is None:
        raise ValueError(f"the archive's name must end in .tar, .tar.gz or .tar.xz, got {out.name}")
    packed: dict[str, list[str]] = {"finished": [], "checkpoint": [], "left_out": []}
    temporary = out.with_name(out.name + ".tmp")
    try:
        with tarfile.open(temporary, mode) as tar:
            for folder, state in _run_folders(log_dir):
                name = folder.relative_to(log_dir).as_posix()
                if state == "unfinished":
                    packed["left_out"].append(name)
                    continue
                newest = None
                if state == "checkpoint":
                    checkpoint = read_checkpoint(folder)
                    assert checkpoint is not None
                    newest = (folder / CHECKPOINT / checkpoint["model"]).parent
                for path in sorted(folder.rglob("*")):
                    if not path.is_file() or path.name.endswith(".tmp"):
                        continue
                    relative = path.relative_to(folder)
                    if relative.parts[0] == CHECKPOINT:  # the newest checkpoint's model; latest.json as read above
                        if newest is None or path.parent != newest or path.name == BUFFER:
                            continue
                    elif path.suffix == ".zip":
                        continue
                    tar.add(path, arcname=f"{name}/{relative.as_posix()}", recursive=False)
                if newest is not None:
                    if (newest / BUFFER).is_file():
                        _add_bytes(
                            tar, f"{name}/{(newest / COMPACT).relative_to(folder).as_posix()}", _compact_file(newest / BUFFER)
                        )
                    _add_bytes(tar, f"{name}/{CHECKPOINT}/{LATEST}", json.dumps(checkpoint, indent=1).encode())
                packed[state].append(name)
    except BaseException:
        # A checkpoint replaced while it was read (the run goes on beside pack), an interruption: no half archive.
        temporary.unlink(missing_ok=True)
        raise
    os.replace(temporary, out)
    return packed


def _compact_file(path: Path) -> bytes:
    """The ``.npz`` bytes of the compact form of the replay buffer pickled at ``path``."""
    from stable_baselines3.common.save_util import load_from_pkl

    try:
        buffer = load_from_pkl(path)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as error:
        raise ValueError(f"cannot read the replay buffer {path}: {error!r}") from error
    data = io.BytesIO()
    np.savez(data, **compact_buffer(buffer))
    return data.getvalue()


def _add_bytes(tar: tarfile.TarFile, name: str, content: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime = len(content), int(time.time())
    tar.addfile(info, io.BytesIO(content))


def _safe(member: tarfile.TarInfo) -> bool:
    path = PurePosixPath(member.name)
    return (member.isfile() or member.isdir()) and not path.is_absolute() and ".." not in path.parts


def _progress(folder: Path) -> float:
    """How far the run in ``folder`` is (:func:`~sb3_t4.experiments.checkpoints.run_progress`)."""
    return run_progress((folder / DONE).is_file(), lambda: read_checkpoint(folder))


def _archived_progress(tar: tarfile.TarFile, names: set[str], run: str) -> float:
    """:func:`_progress` of the copy of ``run`` in ``tar``, read from its members without extracting them."""

    def checkpoint() -> dict[str, Any] | None:
        latest = f"{run}/{CHECKPOINT}/{LATEST}"
        source = tar.extractfile(latest) if latest in names else None
        try:
            state = json.load(source) if source is not None else None
        except ValueError:
            return None
        return checkpoint_state(state, lambda model: f"{run}/{CHECKPOINT}/{model}" in names)

    return run_progress(f"{run}/{DONE}" in names, checkpoint)


def unpack(archive: str | Path, log_dir: str | Path) -> dict[str, list[str]]:
    """
    Put the runs of ``archive`` (written by :func:`pack`, or a plain tar of finished run folders) into ``log_dir``,
    before ``run`` starts there; returns the run folders by what happened: ``unpacked`` (new in ``log_dir``),
    ``replaced`` (the archive's copy is further on: finished, or a later checkpoint, than the one in ``log_dir``, which
    is deleted) and ``kept`` (the one in ``log_dir`` is as far or further on).
    """
    archive, log_dir = Path(archive), Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    done: dict[str, list[str]] = {"unpacked": [], "replaced": [], "kept": []}
    with tarfile.open(archive) as tar:
        unsafe = [member.name for member in tar.getmembers() if not _safe(member)]
        if unsafe:
            raise ValueError(f"{archive} holds links or paths outside its log dir: {unsafe[:3]}")
        members = [member for member in tar.getmembers() if member.isfile()]
        runs = sorted(
            {
                member.name[: -len(f"/{DONE}")]
                if member.name.endswith(f"/{DONE}")
                else member.name[: -len(f"/{CHECKPOINT}/{LATEST}")]
                for member in members
                if member.name.endswith(f"/{DONE}") or member.name.endswith(f"/{CHECKPOINT}/{LATEST}")
            }
        )
        names = {member.name for member in members}
        for run in runs:
            local, staging = log_dir / run, log_dir / (run + ".unpacking")
            shutil.rmtree(staging, ignore_errors=True)  # left by an unpack that was stopped
            if local.exists() and _progress(local) >= _archived_progress(tar, names, run):
                done["kept"].append(run)
                continue
            for member in members:
                if member.name.startswith(run + "/"):
                    target = staging / member.name[len(run) + 1 :]
                    target.parent.mkdir(parents=True, exist_ok=True)
                    source = tar.extractfile(member)
                    assert source is not None
                    with open(target, "wb") as file:
                        shutil.copyfileobj(source, file)
                    os.utime(target, (member.mtime, member.mtime))
            for compact in staging.rglob(COMPACT):
                from stable_baselines3.common.save_util import save_to_pkl

                with np.load(compact) as arrays:
                    buffer = expand_buffer(dict(arrays))
                save_to_pkl(compact.with_name(BUFFER), buffer)
                compact.unlink()
            if local.exists():
                shutil.rmtree(local)
                done["replaced"].append(run)
            else:
                done["unpacked"].append(run)
            os.replace(staging, local)
    return done
