# RL Zoo hyperparameters of qrdqn_pql: sb3_t4's QRDQNMultiStep with Peng's Q(lambda) (operator fixed).
#   python -m rl_zoo3.train --algo qrdqn_pql --env CartPole-v1
# Shipped inside the sb3_t4 package; an explicit -conf FILE still wins, and -params KEY:VALUE overrides
# any key, e.g. -params lambda_:0.9 cap_length:8.
# operator, cap_length, lambda_, operator_kwargs (the operator's own options) and chunk_length (sequence sampling:
# C consecutive starts per chunk, each stored step's target inputs evaluated once) are the multi-step arguments; the rest is SB3's.
#
# Every entry is the zoo's own qrdqn.yml entry (rl_zoo3 2.9), unchanged, plus the trace parameters, so
# that a run differs from --algo qrdqn (one-step QR-DQN) by the target only:
#   cap_length: 5    the segment length K: the paper's Atari update horizon 5 (Appendix D.2), on every task;
#   lambda_: 1.0     Atari, as in the paper's Appendix D.2;
#   lambda_: 0.7     classic control (not in the paper): the package's default, the paper's MuJoCo value.

# === Atari (the zoo's Atari wrapper, 4 stacked frames, CnnPolicy) ===

# Any Atari game not listed by name (the zoo's "atari" key)
atari: &atari-defaults
  env_wrapper:
    - stable_baselines3.common.atari_wrappers.AtariWrapper
  frame_stack: 4
  policy: 'CnnPolicy'
  n_timesteps: !!float 1e7
  learning_starts: 50000
  exploration_fraction: 0.025  # explore 250k steps = 10M * 0.025
  optimize_memory_usage: False
  operator: 'pql'
  cap_length: 5              # K, the paper's update horizon 5
  chunk_length: 1
  lambda_: 1.0               # the paper's Appendix D.2 (Atari: update horizon 5, lambda 1)

PongNoFrameskip-v4:
  <<: *atari-defaults

BreakoutNoFrameskip-v4:
  <<: *atari-defaults

# === Classic control (not in the paper) ===

CartPole-v1:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_rate: !!float 2.3e-3
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 10
  train_freq: 256
  gradient_steps: 128
  exploration_fraction: 0.16
  exploration_final_eps: 0.04
  policy_kwargs: "dict(net_arch=[256, 256], n_quantiles=10)"
  operator: 'pql'
  cap_length: 5              # K, the paper's update horizon 5
  chunk_length: 1
  lambda_: 0.7               # the package's default (the paper's MuJoCo value), not tuned here

LunarLander-v3:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: lin_1.5e-3
  batch_size: 128
  buffer_size: 100000
  learning_starts: 10000
  gamma: 0.995
  target_update_interval: 1
  train_freq: 256
  gradient_steps: -1
  exploration_fraction: 0.24
  exploration_final_eps: 0.18
  policy_kwargs: "dict(net_arch=[256, 256], n_quantiles=170)"
  operator: 'pql'
  cap_length: 5              # K, the paper's update horizon 5
  chunk_length: 1
  lambda_: 0.7               # the package's default (the paper's MuJoCo value), not tuned here

MountainCar-v0:
  n_timesteps: !!float 1.2e5
  policy: 'MlpPolicy'
  learning_rate: !!float 4e-3
  batch_size: 128
  buffer_size: 10000
  learning_starts: 1000
  gamma: 0.98
  target_update_interval: 600
  train_freq: 16
  gradient_steps: 8
  exploration_fraction: 0.2
  exploration_final_eps: 0.07
  policy_kwargs: "dict(net_arch=[256, 256], n_quantiles=25)"
  operator: 'pql'
  cap_length: 5              # K, the paper's update horizon 5
  chunk_length: 1
  lambda_: 0.7               # the package's default (the paper's MuJoCo value), not tuned here

Acrobot-v1:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 6.3e-4
  batch_size: 128
  buffer_size: 50000
  learning_starts: 0
  gamma: 0.99
  target_update_interval: 250
  train_freq: 4
  gradient_steps: -1
  exploration_fraction: 0.12
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[256, 256], n_quantiles=25)"
  operator: 'pql'
  cap_length: 5              # K, the paper's update horizon 5
  chunk_length: 1
  lambda_: 0.7               # the package's default (the paper's MuJoCo value), not tuned here

# Environments not listed above (the zoo's own "default")
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  operator: 'pql'
