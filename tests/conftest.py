import time

import torch as th
from stable_baselines3.common.logger import Logger

import sb3_t4_zoo_hook
from sb3_t4.experiments.runner import single_thread_env

# The networks in the tests are tiny: one thread is fastest and avoids oversubscribing small CI machines.
th.set_num_threads(1)


def same_start(ours, theirs) -> None:
    """Give an SB3 model our buffer content and our weights, and silence both loggers (equivalence tests)."""
    src, dst = ours.replay_buffer, theirs.replay_buffer
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        getattr(dst, name)[:] = getattr(src, name)
    dst.pos, dst.full = src.pos, src.full
    theirs.policy.load_state_dict(ours.policy.state_dict())
    for model in (ours, theirs):
        model.set_logger(Logger(folder=None, output_formats=[]))


def multistep_target(model, data, ent_coef=None):
    """The backbone's critic target on ``data`` (the soft backbones, SAC and TQC, also take their entropy coefficient)."""
    return model._multistep_target(data) if ent_coef is None else model._multistep_target(data, ent_coef)


def zoo_env(**extra: str) -> dict[str, str]:
    """A zoo subprocess's environment in a test: one thread, warnings off, the import hook on unless ``extra`` says."""
    env = single_thread_env()
    env.pop(sb3_t4_zoo_hook.ENV_VAR, None)
    return {**env, **extra}


def wait_until(condition, what: str, timeout: float = 120.0, interval: float = 0.1):
    """Poll ``condition()`` every ``interval`` seconds until it is truthy (its value), failing after ``timeout``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")
