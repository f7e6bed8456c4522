env:
  name: fetch_pick_and_place
  id: FetchPickAndPlace-v4
  horizon: 50
  gamma: 0.98
  goal_dim: 3
  reward:
    _target_: torchrl_ebp.rewards.fetch_reward
    _partial_: true
    distance_threshold: 0.05
  energy:
    pos:
    - 0
    - 3
    quat: null
    clip_max: 0.5
    dt: 0.04
    gravity: 9.81
    mass: 1.0
    inertia:
    - 1.0
    - 1.0
    - 1.0
    weights:
    - 1.0
    - 1.0
    - 1.0
    wrap_angles: true
sampler:
  name: per
  alpha: 0.6
  beta_init: 0.4
  beta_final: 1.0
  eps: 1.0e-06
logger:
  backend: csv
seed: 1
device: auto
threads: 1
run_dir: /root/runs/pnp/fetch_pick_and_place/per/seed1
resume: null
compile: false
compile_mode: default
precision: fp32
epochs: 100
cycles: 50
episodes_per_cycle: 2
batches: 40
eval_episodes: 10
batch_size: 256
buffer_size: 1000000
buffer_device: cpu
collector:
  num_workers: 1
  backend: local
  utd_ratio: null
  batch_episodes: false
  split_cycle: false
  tensor_policy: true
ray:
  address: null
  connect_timeout_s: 30
  cpus_per_worker: 1
  spread: false
her:
  strategy: future
  ratio: 0.8
network:
  hidden:
  - 256
  - 256
  - 256
  init: xavier
optim:
  actor_lr: 0.001
  critic_lr: 0.001
  polyak: 0.95
  action_l2: 1.0
exploration:
  noise_eps: 0.2
  random_eps: 0.3
eval:
  fixed_seeds: 50
  every: 5
analysis:
  energy_td_every: 10
  trajectories: 1000
normalizer:
  clip_obs: 200.0
  clip_range: 5.0
  eps: 0.01
algo:
  name: ddpg
