env:
  split: seen
  objects: []
  scenario: ''
  contact: point
  control_period: 0.1
  episode_time: 4.0
  max_position_step: 0.02
  max_rotation_step: 0.1
  max_joint_step: 0.15
  workspace_xy: 0.25
  workspace_z: 0.45
  lift_height: 0.2
  hold_time: 0.5
  views_per_object: 4
  fresh_views: false
  target_perturbation: 0.0
  bps_points: 32
  bps_radius: 0.12
  max_object_shift: 0.25
  seed: 0
  reward:
    reach_weight: 1.0
    reach_position_scale: 0.06
    reach_rotation_scale: 0.4
    reach_joint_scale: 0.25
    contact_weight: 1.0
    min_contact_pads: 2
    lift_weight: 4.0
    push_weight: 0.5
    push_scale: 0.05
    success_bonus: 50.0
ppo:
  learning_rate: 0.0001
  n_steps: 256
  batch_size: 128
  n_epochs: 10
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  target_kl: 0.05
  log_std_init: -2.0
  net_arch: [256, 256]
bc:
  rounds: 4
  episodes_per_round: 60
  expert_noise: 0.1
  epochs: 150
  value_epochs: 30
  batch_size: 256
  learning_rate: 0.001
  expert:
    approach_speed: 1.0
    close_speed: 1.0
    lift_speed: 1.0
    position_tolerance: 0.01
    rotation_tolerance: 0.1
    joint_tolerance: 0.06
    lift_hysteresis: 0.01
    lift_joint_tolerance: 0.15
checkpoint_every: 10000
final_eval_episodes: 20
stats_window: 50
