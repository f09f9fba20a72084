# Default PPO grasp-policy training (python -m adadex_drake.rl train). Every field is optional; missing ones
# keep the defaults documented in adadex_drake/rl/config.py. Units: m, rad, s.
env:
  split: seen
  contact: point               # ~5-7x real time; hydroelastic is ~0.6x
  control_period: 0.1          # s (10 Hz policy)
  episode_time: 4.0            # s simulated per episode (40 steps)
  max_position_step: 0.02      # m per step at |a| = 1
  max_rotation_step: 0.1       # rad per step
  max_joint_step: 0.15         # rad per step
  lift_height: 0.2             # m, the lift goal
  hold_time: 0.5               # s held without slip for success
  views_per_object: 4          # rendered placements cached per object, re-posed at each reset
  bps_points: 32
  bps_radius: 0.12             # m
  reward:
    reach_weight: 1.0
    contact_weight: 1.0
    lift_weight: 4.0
    min_contact_pads: 2
    push_weight: 0.5
    success_bonus: 50.0
ppo:
  # Fine-tuning the behaviour-cloned policy: a lower learning rate and exploration std than PPO from
  # scratch (3e-4 and 0.37, the runs/ppo_seen_r2 settings, with bc.rounds: 0), so the first updates refine
  # the grasp rather than overwrite it.
  learning_rate: 0.0001
  n_steps: 256                 # per env per update (512 with 2 envs)
  batch_size: 128
  n_epochs: 10
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  target_kl: 0.05
  log_std_init: -2.0             # exploration std 0.135 in action units (2.7 mm, 0.02 rad per step)
  net_arch: [256, 256]
bc:                            # behaviour-cloning warm start (DAgger) from rl/expert.py; rounds: 0 = off
  rounds: 4
  episodes_per_round: 60
  expert_noise: 0.1
  epochs: 150                  # actor epochs after each round (30 underfitted: MSE 0.042 vs 0.008)
  value_epochs: 30
checkpoint_every: 10000
final_eval_episodes: 20
stats_window: 50
