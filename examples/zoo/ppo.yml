# RL Zoo (rl_zoo3 >= 2.9) hyperparameters for PPO on blur-env's registered state ids: the task's
# env behind the moment EKF, acting every 10 fast steps, a flat float32 observation of order one
# (estimators.wrappers.registration), registered by --gym-packages estimators:
#
#   python -m rl_zoo3.train --algo ppo --env TipTiltMirrorVibrationState-v0 --gym-packages estimators \
#       --conf-file examples/zoo/ppo.yml
#
# SB3's default PPO: no hyperparameter is changed; n_timesteps (30 000 agent steps, 15 rollouts
# of 2048) is the budget measured on held-out seeds in docs/task.md (3 seeds: 38.7 px from frame 3
# against 53.7 with no control and 45.1 for the tuned camera loop, no exit).
TipTiltMirrorVibrationState-v0: &defaults
  n_envs: 1
  n_timesteps: !!float 3e4
  policy: 'MlpPolicy'
TipTiltMirrorState-v0: *defaults
TipTiltMirrorDriftState-v0: *defaults
