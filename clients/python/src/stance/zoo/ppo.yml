# rl-baselines3-zoo hyperparameters for Stance (the ones `python -m stance train` uses and the
# shipped clients/python/pretrained/{hopper,biped}-ppo policies were trained with):
#
#   python -m rl_zoo3.train --algo ppo --env stance/Hopper-v0 --gym-packages stance \
#       --conf-file "$(python -c 'import stance.zoo; print(stance.zoo.PPO_YML)')"
#
# env_kwargs are gymnasium.make keywords (see the README's "Python client" section). The
# reward is the environment's default (README "Reward": Raibert's task — speed, apex height,
# level body — priced in energy); the commanded speed is sampled per episode in
# [0.5, 1.5] m/s and observed (`command_speed`), so one policy runs at every speed. The zoo
# steps each of its n_envs as one gym.make environment on the process's shared local server.
# Each robot's default reward is its own only in the energy weight (hopper 4, biped 2): the
# shipped hopper trained for 6e6 steps and the biped for 3e6, each on its default reward (the
# commands are in their folders' READMEs).
stance/Hopper-v0:
  n_envs: 16
  n_timesteps: !!float 6e6
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=True, clip_obs=10.0)"
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  env_kwargs:
    speed: [0.5, 1.5]
    height: 0.6

stance/Biped-v0:
  n_envs: 16
  n_timesteps: !!float 3e6
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=True, clip_obs=10.0)"
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  env_kwargs:
    speed: [0.5, 1.5]
    height: 0.6
