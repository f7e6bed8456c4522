# @package _global_
# SAC (Haarnoja et al. 2018, v2: twin critics, automatic temperature) with the HER normalisers
# and schedule (recipes/agent_sac.py). It explores by sampling its own tanh-Gaussian policy, with
# DDPG's 30 % uniform random actions on top: without them SAC barely moves the object on
# FetchPush and no arm learned (docs/results.md, the exploration sweep).
run_dir: runs/sac/${env.name}/${sampler.name}/seed${seed}   # as experiments.py --algo sac
algo:
  name: sac
  alpha_init: 0.1         # initial temperature alpha (1.0 learned FetchReach slower: docs/recipe.md)
  alpha_lr: 1.0e-3        # Adam on log(alpha)
  target_entropy: auto    # auto: -action_dim; or a number

optim:
  action_l2: 0.0          # SAC has no action penalty (its entropy term regularises the actions)

exploration:              # on top of the policy's samples; both 0: SAC's own exploration only
  noise_eps: 0.0
  random_eps: 0.3
