# FetchSlide: slide the puck to a goal out of reach.
name: fetch_slide
id: FetchSlide-v4
horizon: 50               # T, steps per episode
gamma: 0.98               # 1 - 1/T
goal_dim: 3               # gripper (Reach) or object position
reward:                   # torchrl_ebp.rewards: -(|ag - g| > 0.05), as gymnasium-robotics
  _target_: torchrl_ebp.rewards.fetch_reward
  _partial_: true
  distance_threshold: 0.05
energy:                   # TrajectoryEnergy kwargs (= torchrl_ebp.presets.energy_preset)
  pos: [0, 3]             # achieved_goal[0:3] is (x, y, z)
  quat: null
  clip_max: 0.5           # E_max, the clip of each transition energy
  dt: 0.04
  gravity: 9.81
  mass: 1.0
  inertia: [1.0, 1.0, 1.0]
  weights: [1.0, 1.0, 1.0]   # potential, kinetic, rotational
  wrap_angles: true
