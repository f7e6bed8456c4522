# HandManipulateEggFull: rotate and move the egg to the goal pose (the paper's HandEgg).
name: hand_egg
id: HandManipulateEggFull-v1
horizon: 100              # T, steps per episode
gamma: 0.99               # 1 - 1/T
goal_dim: 7               # object position (x, y, z) + quaternion (w, x, y, z)
reward:                   # torchrl_ebp.rewards: -(d_pos >= thr or d_rot >= 0.1 rad), as gymnasium-robotics
  _target_: torchrl_ebp.rewards.hand_reward
  target_position: random
  target_rotation: xyz
  distance_threshold: 0.01
  rotation_threshold: 0.1
  ignore_z_target_rotation: false
energy:                   # TrajectoryEnergy kwargs (= torchrl_ebp.presets.energy_preset)
  pos: [0, 3]
  quat: [3, 7]
  clip_max: 2.5           # E_max, the clip of each transition energy
  dt: 0.04
  gravity: 9.81
  mass: 1.0
  inertia: [1.0, 1.0, 1.0]
  weights: [1.0, 1.0, 1.0]   # potential, kinetic, rotational
  wrap_angles: true       # false reproduces the authors' unwrapped Euler differences
