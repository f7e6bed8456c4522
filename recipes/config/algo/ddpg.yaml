# @package _global_
# DDPG (the paper's learner): one critic, the HER baselines' tricks (recipes/agent.py).
algo:
  name: ddpg
