"""The common evaluation set and the object-moved diagnostic, shared by the recipe and
``benchmarks/bare_ddpg_her.py`` so that every run of either is scored on the same initial states.

The set is ``n`` reset seeds ``FIXED_EVAL_SEED_BASE + i`` (``i < n``): the same for every arm,
seed and algorithm, and far from the seeds either loop resets its training and test envs with
(``seed + env_steps``, ``seed + 10**9 + epoch``, ``seed * 10**6 + resets``). Each episode starts
with ``env.reset(seed=s)`` and runs ``T`` deterministic steps; success is ``is_success`` at the
last step, and the share solved at reset is that of episodes whose first achieved goal already
earns reward 0 (docs/recipe.md, The common evaluation set).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

FIXED_EVAL_SEED_BASE = 2_000_000_000  # below 2**31: any seed path (int32 included) takes it
OBJECT_MOVED_M = 0.01  # train/object_moved: the object left its start by more than 1 cm


def fixed_eval_seeds(n: int) -> list[int]:
    """The reset seeds of the common evaluation set of ``n`` episodes."""
    if n < 0:
        raise ValueError(f"eval.fixed_seeds={n}: expected a count >= 0 (0 turns it off).")
    return list(range(FIXED_EVAL_SEED_BASE, FIXED_EVAL_SEED_BASE + n))


def is_eval_epoch(epoch: int, every: int) -> bool:
    """Whether the epoch numbered ``epoch`` (1-based) closes with the common evaluation set."""
    return every > 0 and epoch % every == 0


def object_moved(
    achieved_goal: torch.Tensor,
    next_achieved_goal: torch.Tensor,
    episode: torch.Tensor,
    episodes: int,
) -> torch.Tensor:
    """``[episodes]`` bool: which episodes moved their object by more than ``OBJECT_MOVED_M``.

    ``achieved_goal`` and ``next_achieved_goal`` ``[n, G]`` are every frame's goal before and
    after its step (the position in the first 3 columns: the object's in Push, Slide,
    PickAndPlace and the hand tasks, the gripper's in Reach), the frames of each episode in time
    order; ``episode`` ``[n]`` (long, in ``[0, episodes)``) says which episode a frame belongs
    to. An episode has moved when it is ever more than 1 cm from where its first frame started.
    """
    frame = torch.arange(episode.shape[0])
    first = torch.full((episodes,), episode.shape[0], dtype=torch.long)
    first = first.scatter_reduce(0, episode, frame, reduce="amin")
    start = achieved_goal[..., :3].double()[first[episode]]
    distance = (next_achieved_goal[..., :3].double() - start).norm(dim=-1)
    farthest = torch.zeros(episodes, dtype=distance.dtype)
    farthest = farthest.scatter_reduce(0, episode, distance, reduce="amax")
    return farthest > OBJECT_MOVED_M


@torch.no_grad()
def evaluate_fixed_set(
    env,
    policy: Callable,
    seeds: list[int],
    horizon: int,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    device: torch.device | None = None,
) -> tuple[float, float]:
    """``(success, success_at_reset)`` of the deterministic ``policy`` on a TorchRL goal env
    reset with each seed of ``seeds`` (the common evaluation set), ``horizon`` steps each.

    ``env`` is a CPU env of ``make_goal_env``; ``policy`` a TensorDict module on ``device``
    (the learner's). The collectors' envs and every random stream of the run are untouched:
    the episodes draw nothing but their seeded resets.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    on_cpu = device is None or torch.device(device).type == "cpu"

    def act(td):
        return policy(td) if on_cpu else policy(td.to(device)).to("cpu")

    successes, at_reset = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for seed in seeds:
            start = env.reset(seed=seed)
            at_reset.append(reward_fn(start["achieved_goal"], start["desired_goal"]) == 0)
            rollout = env.rollout(
                horizon, act, tensordict=start, auto_reset=False, break_when_any_done=False
            )
            successes.append(rollout["next", "is_success"][-1])
    return _share(successes), _share(at_reset)


def _share(flags: list[torch.Tensor]) -> float:
    return torch.stack([flag.reshape(()) for flag in flags]).double().mean().item()
