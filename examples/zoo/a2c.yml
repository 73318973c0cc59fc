# RL Zoo (rl_zoo3 >= 2.9) hyperparameters for A2C on blur-env's registered state ids
# (examples/zoo/ppo.yml says what they are):
#
#   python -m rl_zoo3.train --algo a2c --env TipTiltMirrorVibrationState-v0 --gym-packages estimators \
#       --conf-file examples/zoo/a2c.yml
#
# SB3's default A2C (5-step rollouts, RMSprop at 7e-4) on 8 envs, so that each update sees
# 40 decisions (the Zoo's usual choice for continuous tasks); not measured on held-out seeds.
TipTiltMirrorVibrationState-v0: &defaults
  n_envs: 8
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
TipTiltMirrorState-v0: *defaults
TipTiltMirrorDriftState-v0: *defaults
