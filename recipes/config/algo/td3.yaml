# @package _global_
# TD3 (Fujimoto et al. 2018) with DDPG's HER tricks, exploration and schedule (recipes/agent_td3.py).
run_dir: runs/td3/${env.name}/${sampler.name}/seed${seed}   # as experiments.py --algo td3
algo:
  name: td3
  policy_noise: 0.2       # std of the target policy's smoothing noise, times max_u
  noise_clip: 0.5         # that noise clipped to [-noise_clip, noise_clip], times max_u
  policy_delay: 2         # the actor is updated on every policy_delay-th critic update
