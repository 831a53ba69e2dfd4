# Hyperparameters for fast_td3.py, fast_sac.py and ppo_baseline.py: the single source of defaults.
#
# Layers, later wins:  defaults  ->  suites.<suite>  ->  tasks.<task>  ->  command line.
# The suite of a task is "playground", "humanoidbench" (HBLike-*, h1hand-*-v0 and the other HumanoidBench ids) or "gymnasium".
# Inside any layer, a mapping under a script's name (fast_td3, fast_sac, ppo) applies to that
# script only; plain keys apply to every script (save_buffer: fast_td3 and fast_sac only), so a
# plain key that a script does not read stops it, as a misspelling.
# Each key is documented in the Args dataclass of the script that reads it (`--help` shows it).
#
# Units: an *iteration* is one step of every env followed by the script's gradient updates.
# total_steps counts environment steps summed over all envs (= iterations x num_envs); intervals
# and learning_starts count iterations, as in the FastTD3 report, so that they do not change when
# num_envs does. Tuned values: the FastTD3 report's and its public release's (github.com/younggyoseo/FastTD3).

# The names a script's section may have (each script's ALGORITHM); any other key of a layer is a plain key.
sections: [fast_td3, fast_sac, ppo]

defaults:
  seed: 1
  device: auto
  num_envs: 128
  num_eval_envs: 16
  total_steps: 19_200_000        # 150k iterations x 128 envs
  max_wall_time_s: 0             # 0: no wall-clock limit
  log_interval: 100
  eval_interval: 5000
  save_interval: 5000
  render_interval: 0             # 0: no videos
  compile: auto
  amp: auto
  compile_mode: reduce-overhead
  wandb_project: null
  # env options (a suite that cannot honour one refuses it)
  episode_length: null
  domain_randomization: false
  push_perturbations: false
  tuned_reward: false
  physics_impl: jax
  menagerie_path: null
  num_workers: null              # CPU suites' worker processes; null: the largest divisor of num_envs up to the CPU count
  nan_injection_rate: 0.0        # fault injection: the probability that an env's observation turns NaN at a step
  # shared by the off-policy scripts
  gamma: 0.99
  save_buffer: on_stop           # the replay buffer beside the checkpoint a stop signal leaves
  obs_normalization: true
  fast_td3:
    overlap: false               # --overlap: the updates run while the envs step (Args.overlap); off until
                                 # it has been measured on a GPU (CPU tests check its order)
    batch_size: 32768
    buffer_size: 51200           # per env: replay holds buffer_size x num_envs transitions
    learning_starts: 10
    num_updates: 2
    num_steps: 1
    tau: 0.1
    critic_lr: 3.0e-4
    actor_lr: 3.0e-4
    critic_lr_end: 3.0e-4
    actor_lr_end: 3.0e-4
    weight_decay: 0.1
    max_grad_norm: 0.0
    actor_hidden_dims: [512, 256, 128]
    critic_hidden_dims: [1024, 512, 256]
    actor_init_scale: 0.01
    num_atoms: 101
    v_min: -250.0
    v_max: 250.0
    use_cdq: true
    reward_normalization: false
    policy_frequency: 2
    std_min: 0.001
    std_max: 0.4
    policy_noise: 0.001
    noise_clip: 0.5
    use_target_actor: false
  fast_sac:                      # fast_sac.py's Args documents each; why these values: its docstrings
    overlap: false               # as fast_td3's
    batch_size: 32768
    buffer_size: 51200           # per env: replay holds buffer_size x num_envs transitions
    learning_starts: 10
    num_updates: 2
    num_steps: 1
    tau: 0.1
    critic_lr: 3.0e-4
    actor_lr: 3.0e-4
    critic_lr_end: 3.0e-4
    actor_lr_end: 3.0e-4
    weight_decay: 0.1
    max_grad_norm: 0.0
    actor_hidden_dims: [512, 256, 128]
    critic_hidden_dims: [1024, 512, 256]
    actor_init_scale: 0.01
    num_atoms: 101
    v_min: -250.0
    v_max: 250.0
    use_cdq: true
    reward_normalization: false
    policy_frequency: 2          # actor and temperature update every 2nd critic update
    log_std_min: -5.0
    log_std_max: 0.0             # std <= 1: beyond, tanh(N(0, std)) only loses entropy and saturates
    autotune: true
    init_alpha: 0.001            # as in the FastTD3 release's FastSAC
    alpha_lr: 3.0e-4
    target_entropy_scale: 1.0    # target entropy -action_dim
  ppo:
    # PPO's *iteration* is a rollout of num_steps_per_env steps of every env, then num_epochs x
    # num_minibatches updates; its intervals count these iterations. Defaults: rsl_rl's
    # (legged_gym) massively parallel PPO.
    log_interval: 10
    eval_interval: 100
    save_interval: 500
    num_steps_per_env: 24
    num_epochs: 5
    num_minibatches: 4
    gae_lambda: 0.95
    learning_rate: 1.0e-3
    schedule: adaptive
    desired_kl: 0.01
    min_lr: 1.0e-5
    max_lr: 1.0e-2
    clip_coef: 0.2
    clip_value_loss: true
    value_loss_coef: 1.0
    ent_coef: 0.01
    max_grad_norm: 1.0
    actor_hidden_dims: [512, 256, 128]
    critic_hidden_dims: [512, 256, 128]
    activation: elu
    init_noise_std: 1.0
    reward_scale: 1.0

suites:
  playground:
    num_envs: 1024
    num_eval_envs: 1024
    total_steps: 153_600_000     # 150k iterations x 1024 envs (the report's base; joystick tasks: 100k)
    gamma: 0.97
    ppo:
      # MuJoCo Playground's Brax PPO settings for locomotion, brax_ppo_config() in
      # mujoco_playground/config/locomotion_params.py (playground 0.2.0), in this script's terms:
      # unroll_length -> num_steps_per_env, num_updates_per_batch -> num_epochs, entropy_cost ->
      # ent_coef, clipping_epsilon -> clip_coef (unset there: Brax's default 0.3), no learning-rate
      # schedule -> fixed, Brax's value loss 0.5 x vf_loss_coefficient (0.5) x mean squared error ->
      # value_loss_coef 0.25, no value clipping, swish -> silu, Brax's default gae_lambda 0.95;
      # discounting 0.97 is the suite's plain gamma. num_timesteps 100M, num_evals 10: an evaluation
      # every ~61 iterations of 8192 x 20 steps. Not Brax's: its policy's std is a state-dependent
      # softplus (~0.69 at the start) under a tanh squash; this script's is rsl_rl's, one learnt std
      # per action starting at init_noise_std (rsl_rl's default 1.0), actions clamped to [-1, 1].
      num_envs: 8192
      total_steps: 100_000_000
      num_steps_per_env: 20
      num_minibatches: 32
      num_epochs: 4
      learning_rate: 3.0e-4
      schedule: fixed
      ent_coef: 0.01
      clip_coef: 0.3
      clip_value_loss: false
      value_loss_coef: 0.25
      gae_lambda: 0.95
      max_grad_norm: 1.0
      reward_scale: 1.0
      obs_normalization: true
      actor_hidden_dims: [128, 128, 128, 128]
      critic_hidden_dims: [256, 256, 256, 256, 256]
      activation: silu
      init_noise_std: 1.0
      log_interval: 5
      eval_interval: 60
      save_interval: 120
    fast_td3:
      buffer_size: 10240
      v_min: -10.0
      v_max: 10.0
    fast_sac:
      buffer_size: 10240
      v_min: -10.0
      v_max: 10.0
  humanoidbench:
    num_envs: 128
    num_eval_envs: 16
    total_steps: 12_800_000      # 100k iterations x 128 envs
  gymnasium:
    num_envs: 16
    num_eval_envs: 4
    total_steps: 2_000_000
    fast_td3:
      batch_size: 8192
      buffer_size: 50000
    fast_sac:
      batch_size: 8192
      buffer_size: 50000

tasks:
  # --- gymnasium ---
  Pendulum-v1:                   # a toy that learns in a minute or two on a laptop CPU
    num_envs: 4
    num_eval_envs: 4
    total_steps: 20_000
    eval_interval: 500
    log_interval: 250
    ppo:                         # learns in ~40k steps (eval > -300 on seeds 1-4); tests/test_ppo_learning.py
      num_envs: 4
      num_eval_envs: 4
      total_steps: 40_960          # 40 iterations of 4 envs x 256 steps
      log_interval: 5
      eval_interval: 10
      save_interval: 0
      gamma: 0.95
      num_steps_per_env: 256
      num_minibatches: 8
      num_epochs: 10
      learning_rate: 1.0e-3
      ent_coef: 0.0
      clip_value_loss: false
      reward_scale: 0.1
      actor_hidden_dims: [64, 64]
      critic_hidden_dims: [64, 64]
    fast_td3:
      num_updates: 4
      batch_size: 256
      actor_hidden_dims: [64, 64]
      critic_hidden_dims: [64, 64]
      v_min: -1600.0
      v_max: 0.0
    fast_sac:
      num_updates: 4
      batch_size: 256
      actor_hidden_dims: [64, 64]
      critic_hidden_dims: [64, 64]
      v_min: -1600.0
      v_max: 0.0
  # --- MuJoCo Playground ---
  T1JoystickFlatTerrain: &humanoid_joystick
    total_steps: 102_400_000     # 100k iterations x 1024 envs
    ppo:                         # locomotion_params.py's T1/G1 joystick overrides (privileged critic obs)
      total_steps: 200_000_000
      clip_coef: 0.2
      ent_coef: 0.005
      actor_hidden_dims: [512, 256, 128]
      critic_hidden_dims: [512, 256, 128]
  T1JoystickRoughTerrain: *humanoid_joystick
  G1JoystickFlatTerrain: *humanoid_joystick
  G1JoystickRoughTerrain: *humanoid_joystick
  Go1JoystickFlatTerrain: &go1
    total_steps: 51_200_000      # 50k iterations x 1024 envs
    ppo:                         # locomotion_params.py's Go1 networks; its steps: 200M joystick, 50M getup
      actor_hidden_dims: [512, 256, 128]
      critic_hidden_dims: [512, 256, 128]
    fast_td3:
      num_updates: 8
      std_min: 0.2
      std_max: 0.8
      policy_noise: 0.2
    fast_sac:
      num_updates: 8
  Go1JoystickRoughTerrain: *go1
  Go1Getup: *go1
  LeapCubeReorient:
    gamma: 0.99
    fast_td3:
      num_steps: 3
      policy_noise: 0.2
      v_min: -50.0
      v_max: 50.0
      use_cdq: false
    fast_sac:
      num_steps: 3
      v_min: -50.0
      v_max: 50.0
      use_cdq: false
  LeapCubeRotateZAxis:
    gamma: 0.99
    fast_td3:
      num_steps: 1
      policy_noise: 0.2
      v_min: -10.0
      v_max: 10.0
      use_cdq: false
    fast_sac:
      num_steps: 1
      v_min: -10.0
      v_max: 10.0
      use_cdq: false
  CheetahRun:                    # DM Control; these work for most DMC tasks
    fast_td3:
      num_steps: 3
      v_min: -500.0
      v_max: 500.0
      std_min: 0.1
      policy_noise: 0.1
    fast_sac:
      num_steps: 3
      v_min: -500.0
      v_max: 500.0
  # --- HumanoidBench (h1hand-*: the real package; 128 envs) ---
  h1hand-reach-v0:
    fast_td3: {v_min: -2000.0, v_max: 2000.0}
    fast_sac: {v_min: -2000.0, v_max: 2000.0}
  h1hand-balance_simple-v0:
    total_steps: 25_600_000      # 200k iterations
  h1hand-balance_hard-v0:
    total_steps: 128_000_000     # 1M iterations
  h1hand-pole-v0:
    total_steps: 19_200_000      # 150k iterations
  h1hand-truck-v0:
    total_steps: 64_000_000      # 500k iterations
    fast_td3: {v_min: -1000.0, v_max: 1000.0}
    fast_sac: {v_min: -1000.0, v_max: 1000.0}
  h1hand-maze-v0:
    fast_td3: {v_min: -1000.0, v_max: 1000.0}
    fast_sac: {v_min: -1000.0, v_max: 1000.0}
  h1hand-push-v0:
    total_steps: 128_000_000     # 1M iterations
    fast_td3: {v_min: -1000.0, v_max: 1000.0}
    fast_sac: {v_min: -1000.0, v_max: 1000.0}
  h1hand-basketball-v0:
    total_steps: 32_000_000      # 250k iterations
    fast_td3: {v_min: -2000.0, v_max: 2000.0}
    fast_sac: {v_min: -2000.0, v_max: 2000.0}
  h1hand-window-v0:
    total_steps: 32_000_000      # 250k iterations
  h1hand-package-v0:
    fast_td3: {v_min: -10000.0, v_max: 10000.0}
    fast_sac: {v_min: -10000.0, v_max: 10000.0}
