# RL Zoo (rl_zoo3 >= 2.9) hyperparameters for TD3 on blur-env's registered state ids
# (examples/zoo/ppo.yml says what they are):
#
#   python -m rl_zoo3.train --algo td3 --env TipTiltMirrorVibrationState-v0 --gym-packages estimators \
#       --conf-file examples/zoo/td3.yml
#
# SB3's default TD3 with Gaussian exploration noise of 0.1 of full scale (the Zoo's usual
# choice; without noise a deterministic actor does not explore) and 1000 random decisions first.
TipTiltMirrorVibrationState-v0: &defaults
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  noise_type: 'normal'
  noise_std: 0.1
  learning_starts: 1000
  buffer_size: 50000
TipTiltMirrorState-v0: *defaults
TipTiltMirrorDriftState-v0: *defaults
