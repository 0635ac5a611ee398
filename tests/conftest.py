import torch as th
from stable_baselines3.common.logger import Logger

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
