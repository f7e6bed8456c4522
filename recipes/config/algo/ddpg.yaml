# @package _global_
# DDPG (the paper's learner): one critic, the HER baselines' tricks
# (recipes/agent.py, recipes/losses.py).
algo:
  name: ddpg
