"""Reinforcement learning: a goal-conditioned PPO grasp policy on the simulated station.

    env.py          GraspEnv (Gymnasium) over MakeGraspStation; stations cached per object
    observation.py  the observation vector (proprioception, command, target grasp, touch, object features)
    reward.py       the staged reward (reach, contact, lift, success bonus)
    config.py       RLConfig / EnvConfig / PPOConfig dataclasses, YAML (assets/rl/default.yaml)
    train.py        PPO (stable-baselines3) on SubprocVecEnv, checkpoints, CSV logs, resumable
    rollout.py      policy rollouts recorded into the attempt store (source "rl")
    policy.py       loading a trained policy; the policy-driven evaluation episode (method `ppo`)
    __main__.py     python -m adadex_drake.rl {train,rollout}

See docs/rl.md.
"""
