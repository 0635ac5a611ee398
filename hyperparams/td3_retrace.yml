# RL Zoo hyperparameters of td3_retrace: sb3_t4's TD3MultiStep with Retrace (operator fixed).
#   python -m rl_zoo3.train --algo td3_retrace --env Walker2d-v5
# Shipped inside the sb3_t4 package; an explicit -conf FILE still wins, and -params KEY:VALUE overrides
# any key, e.g. -params lambda_:0.9 cap_length:8.
# operator, cap_length, lambda_, operator_kwargs (the operator's own options) and chunk_length (sequence sampling:
# C consecutive starts per chunk, each stored step's target inputs evaluated once) are the multi-step arguments; the rest is SB3's.

# === MuJoCo (-v5): the paper's Tables 2-3 in SB3's keys ===

Hopper-v5: &mujoco-defaults
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  buffer_size: 1000000       # 1e6
  gamma: 0.99
  tau: 0.005                 # the paper's Polyak factor 0.995 is SB3's 1 - tau
  learning_starts: 10000
  train_freq: 1
  gradient_steps: 1
  policy_delay: 2
  target_policy_noise: 0.2
  target_noise_clip: 0.5
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  operator: 'retrace'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7

HalfCheetah-v5:
  <<: *mujoco-defaults

Walker2d-v5:
  <<: *mujoco-defaults

Ant-v5:
  <<: *mujoco-defaults

Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6   # as the zoo's Humanoid

# Not in the paper: its MuJoCo settings with a shorter run and warm-up
InvertedPendulum-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 1e5
  learning_starts: 1000

# === Not in the paper: the zoo's own td3.yml entries plus the trace parameters, so that a run
# differs from --algo td3 by the critic target only ===

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: 'normal'
  noise_std: 0.1
  gradient_steps: 1
  train_freq: 1
  learning_rate: !!float 1e-3
  policy_kwargs: "dict(net_arch=[400, 300])"
  operator: 'retrace'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7

LunarLanderContinuous-v3:
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: 'normal'
  noise_std: 0.1
  gradient_steps: 1
  train_freq: 1
  learning_rate: !!float 1e-3
  policy_kwargs: "dict(net_arch=[400, 300])"
  operator: 'retrace'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7

# Environments not listed above
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  operator: 'retrace'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7
