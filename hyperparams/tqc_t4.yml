# RL Zoo hyperparameters of tqc_t4: sb3_t4's TQCMultiStep with T4 (Time To Truncate Trajectory).
#   python -m rl_zoo3.train --algo tqc_t4 --env Walker2d-v5
# Shipped inside the sb3_t4 package; an explicit -conf FILE still wins, and -params KEY:VALUE overrides
# any key, e.g. -params lambda_:0.9 cap_length:8 operator_kwargs:"dict(disagreement='coupling')".
# operator, cap_length, lambda_, operator_kwargs (the operator's own options) and chunk_length (sequence sampling:
# C consecutive starts per chunk, each stored step's target inputs evaluated once) are TQCMultiStep arguments; the rest is sb3-contrib's TQC.
#
# Every entry is the zoo's own tqc.yml entry (rl_zoo3 2.9) plus the trace parameters, so that a run differs from
# --algo tqc (one-step TQC) by the critic target only:
#   cap_length: 5    the segment length K, the paper's MuJoCo value (Table 3);
#   lambda_: 0.7     the paper's MuJoCo value (Table 3);
#   chunk_length: 1  independent segments (sequence sampling off).
# Where this file differs from the zoo's tqc.yml:
#   - the MuJoCo tasks are the Gymnasium 1.x -v5 ones (the zoo lists HalfCheetah-v4, ...; -v5 is what every other
#     sb3_t4 YAML targets, and Gymnasium 1.x warns that -v4 is out of date); the settings are the zoo's -v4 ones;
#   - the entries that use gSDE (MountainCarContinuous-v0, BipedalWalker-v3, the PyBullet tasks, A1Walking-v0: T4
#     and Retrace refuse gSDE, whose behaviour density is not modelled) or HER (the Fetch, Panda and parking tasks:
#     HerReplayBuffer is refused, its relabelled goals do not fit stored segments) are left out, as are the tasks
#     outside Gymnasium without gSDE (MinitaurBulletEnv-v0, CarRacing-v0 with its autoencoder, RocketLander-v0).

# === MuJoCo (-v5): the zoo's tqc.yml -v4 entries (TQC's defaults: learning_rate 3e-4, batch_size 256,
# buffer_size 1e6, tau 0.005, gamma 0.99, 2 critics of 25 quantiles, 2 dropped per critic, net_arch [256, 256]) ===

HalfCheetah-v5: &mujoco-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  operator: 't4'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7
  # operator_kwargs: {disagreement: 'coupling'}  # T4's own option; its default is the paper's proxy (Eq. 16)

Ant-v5:
  <<: *mujoco-defaults

Hopper-v5:
  <<: *mujoco-defaults
  top_quantiles_to_drop_per_net: 5

Walker2d-v5:
  <<: *mujoco-defaults

Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

Swimmer-v5:
  <<: *mujoco-defaults
  gamma: 0.999

# === Classic control and Box2D: the zoo's tqc.yml entries ===

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  operator: 't4'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7
  # operator_kwargs: {disagreement: 'coupling'}  # T4's own option; its default is the paper's proxy (Eq. 16)

LunarLanderContinuous-v3:
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  learning_rate: lin_7.3e-4
  buffer_size: 1000000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 10000
  policy_kwargs: "dict(net_arch=[400, 300])"
  operator: 't4'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7
  # operator_kwargs: {disagreement: 'coupling'}  # T4's own option; its default is the paper's proxy (Eq. 16)

BipedalWalkerHardcore-v3:
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  learning_rate: lin_7.3e-4
  buffer_size: 1000000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 10000
  policy_kwargs: "dict(net_arch=[400, 300])"
  operator: 't4'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7
  # operator_kwargs: {disagreement: 'coupling'}  # T4's own option; its default is the paper's proxy (Eq. 16)

# Environments not listed above
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  operator: 't4'
  cap_length: 5
  chunk_length: 1
  lambda_: 0.7
  # operator_kwargs: {disagreement: 'coupling'}  # T4's own option; its default is the paper's proxy (Eq. 16)
