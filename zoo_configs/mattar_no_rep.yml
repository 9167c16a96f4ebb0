# rl-baselines3-zoo hyperparameters for MATTAR, keyed by the gymnasium id given to --env.
# The --env task is the first source task; `sources` lists the others (paper budgets: 2M policy
# steps, 50k random-policy steps per source for the representation explainer).
# Train:  python -m sb3_mattar.zoo train --algo mattar --env mattar/Spread-4-v0 -conf zoo_configs/mattar.yml
# Ablations with the same keys: zoo_configs/mattar_zero_rep.yml ("0 task rep."),
# zoo_configs/mattar_no_rep.yml ("w/o task rep.").
# Ablation 'w/o task rep.': no explainer, no z, no phase 1.

mattar/Spread-4-v0:
  policy: PINPolicy
  n_timesteps: !!float 2000000.0
  n_envs: 8
  monitor_kwargs: dict(info_keywords=('is_success',))
  sources:
    - mattar/Spread-2-v0
    - mattar/Spread-7-v0
    - mattar/Spread-9-v0
  # Spread's own settings (docs/results.md, "Learning the sources"): pymarl's gamma 0.99 and lr 5e-4
  # learnt Spread-4 about half as well per step; batches capped at 128 agent-episodes
  learning_rate: !!float 1e-3
  gamma: 0.95
  batch_agents: 128
  batch_size: 32
  buffer_size: 5000
  target_update_interval: 200
  exploration_steps: 50000
  task_rep_dim: 32
  phase1_kwargs:
    steps: 50000
  transfer_kwargs:
    lambda_h: 0.1
  use_task_rep: False

mattar/Gather-4-v0:
  policy: PINPolicy
  n_timesteps: !!float 2000000.0
  n_envs: 8
  monitor_kwargs: dict(info_keywords=('is_success',))
  sources:
    - mattar/Gather-2-v0
    - mattar/Gather-7-v0
    - mattar/Gather-9-v0
  learning_rate: !!float 5e-4
  batch_size: 32
  buffer_size: 5000
  target_update_interval: 200
  exploration_steps: 50000
  task_rep_dim: 32
  phase1_kwargs:
    steps: 50000
  transfer_kwargs:
    lambda_h: 0.1
  use_task_rep: False

mattar/Navigation-0-v0:
  policy: PINPolicy
  n_timesteps: !!float 500000.0
  n_envs: 8
  monitor_kwargs: dict(info_keywords=('is_success',))
  sources:
    - mattar/Navigation-1-v0
    - mattar/Navigation-2-v0
    - mattar/Navigation-3-v0
    - mattar/Navigation-4-v0
    - mattar/Navigation-5-v0
    - mattar/Navigation-6-v0
    - mattar/Navigation-7-v0
  learning_rate: !!float 5e-4
  batch_size: 32
  buffer_size: 5000
  target_update_interval: 200
  # epsilon anneals over each goal's own steps: a fifth of its 62.5k
  exploration_steps: 12500
  task_rep_dim: 32
  phase1_kwargs:
    steps: 50000
  transfer_kwargs:
    lambda_h: 0.1
  use_task_rep: False

mattar/MPESpread-3-v0:
  policy: PINPolicy
  n_timesteps: !!float 2000000.0
  n_envs: 8
  monitor_kwargs: dict(info_keywords=('is_success',))
  sources:
    - mattar/MPESpread-2-v0
    - mattar/MPESpread-4-v0
  learning_rate: !!float 5e-4
  batch_size: 32
  buffer_size: 5000
  target_update_interval: 200
  exploration_steps: 50000
  task_rep_dim: 32
  phase1_kwargs:
    steps: 50000
  transfer_kwargs:
    lambda_h: 0.1
  use_task_rep: False

# Any other mattar/ id: trained alone (no extra sources).
default:
  policy: PINPolicy
  n_timesteps: !!float 1e6
  n_envs: 8
  monitor_kwargs: dict(info_keywords=('is_success',))
  use_task_rep: False
