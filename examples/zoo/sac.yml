# RL Zoo (rl_zoo3 >= 2.9) hyperparameters for SAC on blur-env's registered state ids
# (examples/zoo/ppo.yml says what they are):
#
#   python -m rl_zoo3.train --algo sac --env TipTiltMirrorVibrationState-v0 --gym-packages estimators \
#       --conf-file examples/zoo/sac.yml
#
# SB3's default SAC (a gradient step per decision, batches of 256, automatic entropy), with
# 1000 random decisions first and a buffer that holds the whole run.
TipTiltMirrorVibrationState-v0: &defaults
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 50000
TipTiltMirrorState-v0: *defaults
TipTiltMirrorDriftState-v0: *defaults
