"""
Which running Optuna trials still have a live worker: the tag and heartbeat an ``-optimize`` worker writes on each of
its trials, and the check a tuning driver makes before it counts a study.

A worker killed mid-trial (its machine stopped, its job ended, SIGKILL) leaves that trial RUNNING in the storage for
good: Optuna's own heartbeat exists for RDB storages only, and RL Zoo's ``--max-total-trials`` counts running
trials, so a resumed study would stop short of the trials it was asked for. Every trial that sb3_t4's samplers draw
(each zoo algorithm of sb3_t4, and the zoo's own ones once :func:`sb3_t4.zoo.register` has run) therefore carries:

- :data:`WORKER_ATTR`, who runs it: host name, this kernel's boot id and PID namespace, process id and that
  process's start time, and the heartbeat interval;
- :data:`HEARTBEAT_ATTR`, the time of the worker's last heartbeat, refreshed every ``interval`` seconds
  (:data:`HEARTBEAT_VARIABLE`, default :data:`HEARTBEAT_INTERVAL`) by a daemon thread until the trial ends.

:func:`trial_liveness` judges a running trial from them: on the machine (and PID namespace) it was started in, by
whether that very process still runs; elsewhere, by whether its heartbeat is younger than :data:`STALE_BEATS`
intervals. :func:`fail_dead_trials` marks the dead ones FAIL and enqueues their parameters again (at most
:data:`MAX_RERUNS` times over), so that an enqueued configuration is still measured. A running trial without the tag
(a worker without sb3_t4's import hook) is left as it is: nothing says whether its worker lives.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = [
    "HEARTBEAT_ATTR",
    "HEARTBEAT_INTERVAL",
    "HEARTBEAT_VARIABLE",
    "MAX_RERUNS",
    "RERUN_ATTR",
    "STALE_BEATS",
    "WORKER_ATTR",
    "fail_dead_trials",
    "trial_liveness",
    "watch_trial",
    "with_heartbeat",
    "worker_identity",
]

WORKER_ATTR = "sb3_t4_worker"
HEARTBEAT_ATTR = "sb3_t4_heartbeat"
#: The user attribute of a trial enqueued again after its worker died: the number of the dead trial.
RERUN_ATTR = "sb3_t4_rerun_of"
#: The user attribute that a driver sets on a trial it marked FAIL: why.
FAILED_ATTR = "sb3_t4_failed"
#: The environment variable with the seconds between a worker's heartbeats.
HEARTBEAT_VARIABLE = "SB3_T4_TRIAL_HEARTBEAT"
HEARTBEAT_INTERVAL = 30.0
#: A trial on another machine is dead when its heartbeat is older than this many of its intervals.
STALE_BEATS = 10
#: How many times the parameters of a trial whose worker died are enqueued again (a trial that keeps dying, say of
#: memory, is given up after that).
MAX_RERUNS = 2


def _read(path: str) -> str | None:
    try:
        with open(path) as file:
            return file.read().strip()
    except OSError:
        return None


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` in clock ticks since boot (Linux), which tells a reused pid from its first owner."""
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # field 22 of proc(5), counted after the command name


def _machine() -> str:
    """This host, kernel boot and PID namespace: where a pid names the same process."""
    try:
        namespace = os.readlink("/proc/self/ns/pid")
    except OSError:
        namespace = ""
    return f"{socket.gethostname()}|{_read('/proc/sys/kernel/random/boot_id') or ''}|{namespace}"


def heartbeat_interval() -> float:
    text = os.environ.get(HEARTBEAT_VARIABLE, "").strip()
    if not text:
        return HEARTBEAT_INTERVAL
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if value <= 0:
        raise ValueError(f"{HEARTBEAT_VARIABLE} must be a positive number of seconds, got {text!r}")
    return value


def worker_identity() -> dict[str, Any]:
    """What :data:`WORKER_ATTR` holds for a trial of this process."""
    pid = os.getpid()
    return {
        "host": socket.gethostname(),
        "machine": _machine(),
        "pid": pid,
        "process_start": _process_start(pid),
        "interval": heartbeat_interval(),
    }


class _Heartbeat:
    def __init__(self, trial: Any, interval: float) -> None:
        self.trial = trial
        self.interval = interval
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"sb3_t4-heartbeat-{trial.number}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        import optuna

        while not self.stopped.wait(self.interval):
            try:
                self.trial.set_user_attr(HEARTBEAT_ATTR, time.time())
            except optuna.exceptions.UpdateFinishedTrialError:
                return  # the trial ended
            except Exception:
                continue  # a storage that does not answer now: the next beat tries again

    def stop(self) -> None:
        self.stopped.set()


_current: _Heartbeat | None = None
_lock = threading.Lock()


def watch_trial(trial: Any) -> None:
    """Tag ``trial`` with this worker (:data:`WORKER_ATTR`) and keep its heartbeat until it ends (or this process
    starts another trial). A trial without storage (``FixedTrial``) is left alone."""
    global _current
    if not hasattr(trial, "set_user_attr") or getattr(trial, "_trial_id", None) is None:
        return
    identity = worker_identity()
    trial.set_user_attr(WORKER_ATTR, identity)
    trial.set_user_attr(HEARTBEAT_ATTR, time.time())
    with _lock:
        if _current is not None:
            _current.stop()
        _current = _Heartbeat(trial, identity["interval"])


def with_heartbeat(sampler: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
    """``sampler`` (a zoo ``HYPERPARAMS_SAMPLER`` entry) that first calls :func:`watch_trial` on its trial."""
    if getattr(sampler, "_sb3_t4_watched", None) is not None:
        return sampler

    def watched(trial: Any, *args: Any, **kwargs: Any) -> dict[str, Any]:
        watch_trial(trial)
        return sampler(trial, *args, **kwargs)

    watched.__name__ = watched.__qualname__ = getattr(sampler, "__name__", "sampler")
    watched.__doc__ = sampler.__doc__
    watched._sb3_t4_watched = sampler  # type: ignore[attr-defined]
    return watched


def trial_liveness(trial: Any, now: float | None = None) -> tuple[bool | None, str]:
    """
    Whether the worker of a RUNNING ``trial`` (a ``FrozenTrial``) lives: ``True`` / ``False`` with the reason, or
    ``None`` when the trial carries no :data:`WORKER_ATTR` (nothing to judge it by).
    """
    worker = trial.user_attrs.get(WORKER_ATTR)
    if not isinstance(worker, dict):
        return None, "no worker tag"
    where = f"pid {worker.get('pid')} on {worker.get('host')}"
    if worker.get("machine") == _machine() and worker.get("pid") is not None:
        start = _process_start(int(worker["pid"]))
        if start is None:
            return False, f"its worker ({where}) is gone"
        if worker.get("process_start") is not None and start != worker["process_start"]:
            return False, f"its worker ({where}) is gone (the pid now belongs to another process)"
        return True, f"its worker ({where}) runs"
    beat = trial.user_attrs.get(HEARTBEAT_ATTR)
    interval = float(worker.get("interval") or HEARTBEAT_INTERVAL)
    now = time.time() if now is None else now
    if not isinstance(beat, int | float):
        return False, f"its worker ({where}) never beat"
    age = now - float(beat)
    if age > STALE_BEATS * interval:
        return False, f"its worker ({where}) has not beaten for {age:.0f} s (every {interval:g} s expected)"
    return True, f"its worker ({where}) beat {age:.0f} s ago"


def fail_dead_trials(study: Any, now: float | None = None) -> list[tuple[int, str]]:
    """
    Mark FAIL every RUNNING trial of ``study`` whose worker is dead (:func:`trial_liveness`), with the reason in its
    :data:`FAILED_ATTR`, and enqueue its parameters again (user attribute :data:`RERUN_ATTR`, the enqueued
    configuration's own attributes kept) unless it is already the :data:`MAX_RERUNS`-th rerun. Returns the numbers and
    reasons of the trials it marked. A trial that ends while this runs is left as it ended.
    """
    import optuna

    failed = []
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        alive, reason = trial_liveness(trial, now)
        if alive is not False:
            continue
        storage = study._storage
        try:
            storage.set_trial_user_attr(trial._trial_id, FAILED_ATTR, reason)
            if not storage.set_trial_state_values(trial._trial_id, state=optuna.trial.TrialState.FAIL):
                continue
        except optuna.exceptions.UpdateFinishedTrialError:
            continue  # it finished meanwhile (or another driver marked it)
        failed.append((trial.number, reason))
        reruns = int(trial.user_attrs.get("sb3_t4_reruns", 0))
        if trial.params and reruns < MAX_RERUNS:
            keep = {
                key: value
                for key, value in trial.user_attrs.items()
                if key not in (WORKER_ATTR, HEARTBEAT_ATTR, FAILED_ATTR, RERUN_ATTR, "sb3_t4_reruns")
            }
            study.enqueue_trial(dict(trial.params), user_attrs={**keep, RERUN_ATTR: trial.number, "sb3_t4_reruns": reruns + 1})
    return failed
