"""How many FetchPush test episodes start with the object already within 5 cm of the goal, for
the test seeds of ``bare_ddpg_her.py`` (a seeded reset per episode) and of the recipe (one seeded
reset per test batch): the success a policy gets without pushing (the HER parity finding).

    python benchmarks/episodes_at_goal.py
"""

import gymnasium
import gymnasium_robotics
import numpy as np

gymnasium.register_envs(gymnasium_robotics)
env = gymnasium.make("FetchPush-v4")


def at_goal(ob):
    return np.linalg.norm(ob["achieved_goal"] - ob["desired_goal"]) < 0.05


for seed in (1, 2, 3):
    # bare, per-episode seeds: resets counts 100 training + 10 test resets per epoch
    ep, resets = [], 0
    for _epoch in range(30):
        resets += 100
        for _ in range(10):
            resets += 1
            ob, _ = env.reset(seed=seed * 10**6 + resets)
            ep.append(at_goal(ob))
    rec = []
    for epoch in range(30):
        env.reset(seed=seed + 10**9 + epoch)
        for _ in range(10):
            ob, _ = env.reset()
            rec.append(at_goal(ob))
    ep, rec = np.array(ep), np.array(rec)
    print(
        f"seed {seed}: test episodes starting at the goal: per-episode seeds {ep.mean():.3f} "
        f"(last 5 epochs {ep[-50:].mean():.2f}), recipe seeds {rec.mean():.3f} "
        f"(last 5 {rec[-50:].mean():.2f})"
    )
