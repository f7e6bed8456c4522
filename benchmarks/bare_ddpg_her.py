"""DDPG + HER on plain tensors (no TorchRL): the floor ``training_overhead.py`` measures the
recipe against. CleanRL-style, every hyperparameter is the recipe's (SPEC §4): a cycle of
``episodes`` exploring episodes, the normaliser update, ``batches`` updates of ``batch_size``
and one polyak update; HER ``future`` with ratio 0.8; 3×256 ReLU actor and critic, the clipped
target, the action L2 penalty, Adam, polyak 0.95.

The envs are gymnasium's; ``num_envs > 1`` steps the episodes of a cycle together in one
vector env (one policy call a step): ``vector="sync"`` (``SyncVectorEnv``, as the recipe's
batched collection) or ``"async"`` (``AsyncVectorEnv``: one process per env, as the recipe's
``collector.num_workers``).

Details: docs/benchmarks.md (The learning loop).
"""

from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

import gymnasium
import gymnasium_robotics
import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from evaluation import fixed_eval_seeds, is_eval_epoch, object_moved  # noqa: E402

gymnasium.register_envs(gymnasium_robotics)


INITS = ("xavier", "default")


def mlp(inputs: int, outputs: int, hidden=(256, 256, 256), init: str = "xavier") -> nn.Sequential:
    """ReLU MLP; ``init="xavier"``: every layer Xavier-uniform with zero biases (the recipe's);
    ``"default"``: PyTorch's ``nn.Linear`` init, as the public implementations keep."""
    if init not in INITS:
        raise ValueError(f"init={init!r}: expected one of {INITS}.")
    layers, width = [], inputs
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, outputs))
    for layer in layers:
        if isinstance(layer, nn.Linear) and init == "xavier":
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class Normalizer:
    """Running mean/std (float64 sums), ``clip((clip(x, ±clip_obs) - mean) / std, ±5)``."""

    def __init__(self, size: int, eps=0.01, clip_range=5.0, clip_obs=200.0):
        self.sum, self.sumsq, self.count = (
            torch.zeros(size, dtype=torch.float64),
            torch.zeros(size, dtype=torch.float64),
            0,
        )
        self.mean, self.std = torch.zeros(size), torch.ones(size)
        self.eps, self.clip_range, self.clip_obs = eps, clip_range, clip_obs

    def update(self, x: torch.Tensor) -> None:
        x = x.clamp(-self.clip_obs, self.clip_obs).double()
        self.sum += x.sum(0)
        self.sumsq += x.pow(2).sum(0)
        self.count += x.shape[0]
        mean = self.sum / self.count
        self.mean = mean.float()
        self.std = (self.sumsq / self.count - mean.pow(2)).clamp_min(self.eps**2).sqrt().float()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(-self.clip_obs, self.clip_obs)
        return ((x - self.mean) / self.std).clamp(-self.clip_range, self.clip_range)


def _vector_envs(env_id: str, num_envs: int, vector: str, episodes: int, eval_episodes: int):
    """Training and test vector envs: ``num_envs`` envs each (``sync``: the test envs step all
    ``eval_episodes`` together, one process; ``async``: ``num_envs`` processes each)."""
    kinds = {"sync": gymnasium.vector.SyncVectorEnv, "async": gymnasium.vector.AsyncVectorEnv}
    if vector not in kinds:
        raise ValueError(f"vector={vector!r}: expected one of {sorted(kinds)}.")
    if vector == "async" and (episodes % num_envs or eval_episodes % num_envs):
        raise ValueError(
            f"vector='async': episodes={episodes} and eval_episodes={eval_episodes} must be "
            f"multiples of num_envs={num_envs}."
        )
    make = [lambda: gymnasium.make(env_id)]
    eval_envs = num_envs if vector == "async" else (eval_episodes if num_envs > 1 else 1)
    return kinds[vector](make * num_envs), kinds[vector](make * eval_envs)


class BareDDPGHER:
    """One learner and its envs; :meth:`cycle`, :meth:`test` and :meth:`checkpoint` are
    timed by the caller (``self.times`` gets collect/sample/update seconds per cycle)."""

    def __init__(
        self,
        env_id: str,
        *,
        seed: int,
        episodes: int,
        batches: int,
        batch_size: int,
        buffer_size: int,
        gamma: float,
        horizon: int,
        num_envs: int = 1,
        vector: str = "sync",
        eval_episodes: int = 10,
        noise_eps=0.2,
        random_eps=0.3,
        her_ratio=0.8,
        lr=1e-3,
        polyak=0.95,
        action_l2=1.0,
        threshold=0.05,
        seeding="episode",
        init="xavier",
    ):
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.num_envs = num_envs
        self.envs, self.eval_envs = _vector_envs(env_id, num_envs, vector, episodes, eval_episodes)
        space = self.envs.single_observation_space
        self.O, self.G = space["observation"].shape[0], space["desired_goal"].shape[0]
        self.A = self.envs.single_action_space.shape[0]
        self.max_u = float(self.envs.single_action_space.high.max())
        self.T, self.episodes, self.batches, self.B = horizon, episodes, batches, batch_size
        self.eval_episodes, self.seed, self.resets = eval_episodes, seed, 0
        # "episode": each episode's reset seeded; "recipe": the recipe's scheme (a swap test)
        if seeding not in ("episode", "recipe"):
            raise ValueError(f"seeding={seeding!r}: expected 'episode' or 'recipe'.")
        self.seeding, self.env_steps, self.tests = seeding, 0, 0
        self.gamma, self.noise_eps, self.random_eps = gamma, noise_eps, random_eps
        self.her_ratio, self.polyak, self.action_l2, self.threshold = (
            her_ratio,
            polyak,
            action_l2,
            threshold,
        )
        self.size = buffer_size // horizon  # whole episodes
        self.obs = torch.zeros(self.size, horizon + 1, self.O)
        self.ag = torch.zeros(self.size, horizon + 1, self.G)
        self.g = torch.zeros(self.size, horizon, self.G)
        self.u = torch.zeros(self.size, horizon, self.A)
        self.stored = 0  # episodes written so far (ring buffer of episodes)
        self.o_norm, self.g_norm = Normalizer(self.O), Normalizer(self.G)
        self.actor = mlp(self.O + self.G, self.A, init=init)
        self.critic = mlp(self.O + self.G + self.A, 1, init=init)
        self.actor_t, self.critic_t = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        # fused: as the recipe's optimizer (torch's fastest Adam on CPU)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.times: dict[str, list[float]] = {"collect": [], "sample": [], "update": []}
        self.moved: list[torch.Tensor] = []  # per training episode: the object moved > 1 cm
        self.env_id, self.fixed_env = env_id, None  # the common evaluation set's env, made on use

    # ---- acting ------------------------------------------------------------------------------
    def pi(self, actor, o, g) -> torch.Tensor:
        return self.max_u * torch.tanh(actor(torch.cat([self.o_norm(o), self.g_norm(g)], -1)))

    def q(self, critic, o, g, u) -> torch.Tensor:
        return critic(torch.cat([self.o_norm(o), self.g_norm(g), u / self.max_u], -1))

    @torch.no_grad()
    def act(self, o, g, explore: bool) -> np.ndarray:
        u = self.pi(self.actor, o, g)
        if explore:
            u = (u + self.noise_eps * self.max_u * torch.randn_like(u)).clamp(
                -self.max_u, self.max_u
            )
            random = torch.rand(u.shape[0], 1) < self.random_eps
            u = torch.where(random, torch.empty_like(u).uniform_(-self.max_u, self.max_u), u)
        return u.numpy()

    def rollout(self, envs, n_episodes: int, explore: bool):
        """``n_episodes`` whole episodes: obs/ag ``[n, T+1, ·]``, g ``[n, T, G]``, u, success
        and whether each started solved (``at_reset``)."""
        out = {"obs": [], "ag": [], "g": [], "u": [], "success": [], "at_reset": []}
        if self.seeding == "recipe":  # as recipes/workers.collect: one seeded reset per batch
            base = self.seed + (self.env_steps if explore else 10**9 + self.tests)
            envs.reset(seed=base)
        for _ in range(n_episodes // envs.num_envs):
            self.resets += 1
            if self.seeding == "recipe":
                ob, _ = envs.reset()
            else:
                ob, _ = envs.reset(seed=self.seed * 10**6 + self.resets * envs.num_envs)
            obs, ag, g, u = [ob["observation"]], [ob["achieved_goal"]], [], []
            out["at_reset"].append(self.solved(ob["achieved_goal"], ob["desired_goal"]))
            for _ in range(self.T):
                g.append(ob["desired_goal"])
                action = self.act(
                    torch.from_numpy(ob["observation"]).float(),
                    torch.from_numpy(ob["desired_goal"]).float(),
                    explore,
                )
                ob, _, _, _, info = envs.step(action)
                obs.append(ob["observation"])
                ag.append(ob["achieved_goal"])
                u.append(action)
            for key, seq in (("obs", obs), ("ag", ag), ("g", g), ("u", u)):
                out[key].append(torch.from_numpy(np.stack(seq, 1)).float())
            out["success"].append(torch.as_tensor(info["is_success"], dtype=torch.float32))
        out = {k: torch.cat(v) for k, v in out.items()}
        if explore:
            self.env_steps += n_episodes * self.T
            self.moved.append(self.object_moved(out["ag"]))
        else:
            self.tests += 1
        return out

    def reward(self, achieved_goal: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``[..., 1]``: 0 within ``threshold`` of the goal, else −1 (the recipe's
        ``fetch_reward``): the relabeled batches' rewards and the at-reset test."""
        return -((achieved_goal - goal).norm(dim=-1, keepdim=True) > self.threshold).float()

    def solved(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> torch.Tensor:
        """``[n]`` float: reward 0 (within the threshold), as the recipe's ``reward_fn == 0``."""
        goals = (torch.as_tensor(np.asarray(goal)) for goal in (achieved_goal, desired_goal))
        return (self.reward(*goals) == 0).float().reshape(-1)

    def object_moved(self, ag: torch.Tensor) -> torch.Tensor:
        """``[n]`` bool of episodes ``ag`` ``[n, T+1, G]``: the recipe's ``train/object_moved``."""
        n = ag.shape[0]
        episode = torch.arange(n).repeat_interleave(self.T)
        return object_moved(
            ag[:, :-1].reshape(n * self.T, -1), ag[:, 1:].reshape(n * self.T, -1), episode, n
        )

    def test_fixed_set(self, seeds: list[int]) -> tuple[float, float]:
        """``(success, success_at_reset)`` on the common evaluation set: one env, each episode
        reset with its seed, deterministic actions (as the recipe's ``evaluate_fixed_set``)."""
        if self.fixed_env is None:
            self.fixed_env = gymnasium.make(self.env_id)
        success, at_reset = [], []
        for seed in seeds:
            ob, _ = self.fixed_env.reset(seed=seed)
            at_reset.append(self.solved(ob["achieved_goal"], ob["desired_goal"]))
            for _ in range(self.T):
                action = self.act(
                    torch.from_numpy(ob["observation"]).float()[None],
                    torch.from_numpy(ob["desired_goal"]).float()[None],
                    explore=False,
                )
                ob, _, _, _, info = self.fixed_env.step(action[0])
            success.append(float(info["is_success"]))
        return float(np.mean(success)), float(torch.cat(at_reset).double().mean())

    # ---- storing and sampling ----------------------------------------------------------------
    def store(self, ep) -> None:
        n = ep["obs"].shape[0]
        rows = torch.arange(self.stored, self.stored + n) % self.size
        for key in ("obs", "ag", "g", "u"):
            getattr(self, key)[rows] = ep[key]
        self.stored += n
        # normalisers: E·T transitions of the new episodes, relabeled as the training batches
        batch = self.relabel(ep["obs"], ep["ag"], ep["g"], ep["u"], n * self.T)
        self.o_norm.update(batch["o"])
        self.g_norm.update(batch["g"])

    def relabel(self, obs, ag, g, u, batch_size: int) -> dict:
        n = obs.shape[0]
        ep = torch.randint(n, (batch_size,))
        t = torch.randint(self.T, (batch_size,))
        her = torch.rand(batch_size) < self.her_ratio
        future = t + 1 + (torch.rand(batch_size) * (self.T - t)).long()
        goal = torch.where(her.unsqueeze(-1), ag[ep, future], g[ep, t])
        ag_next = ag[ep, t + 1]
        reward = self.reward(ag_next, goal)
        return {"o": obs[ep, t], "o2": obs[ep, t + 1], "g": goal, "u": u[ep, t], "r": reward}

    def sample(self) -> dict:
        n = min(self.stored, self.size)
        return self.relabel(self.obs[:n], self.ag[:n], self.g[:n], self.u[:n], self.B)

    # ---- learning ----------------------------------------------------------------------------
    def update(self, b: dict) -> None:
        """Both losses on the current nets, one backward, one Adam step each (as the recipe:
        the actor loss reads the critic with its parameters detached)."""
        with torch.no_grad():
            q_next = self.q(self.critic_t, b["o2"], b["g"], self.pi(self.actor_t, b["o2"], b["g"]))
            y = (b["r"] + self.gamma * q_next).clamp(-1.0 / (1.0 - self.gamma), 0.0)
        critic_loss = (self.q(self.critic, b["o"], b["g"], b["u"]) - y).pow(2).mean()
        pi = self.pi(self.actor, b["o"], b["g"])
        self.critic.requires_grad_(False)
        actor_loss = (
            -self.q(self.critic, b["o"], b["g"], pi).mean()
            + self.action_l2 * (pi / self.max_u).pow(2).mean()
        )
        self.critic.requires_grad_(True)
        self.actor_opt.zero_grad()
        self.critic_opt.zero_grad()
        (critic_loss + actor_loss).backward()
        self.critic_opt.step()
        self.actor_opt.step()

    @torch.no_grad()
    def polyak_update(self) -> None:
        for net, target in ((self.actor, self.actor_t), (self.critic, self.critic_t)):
            for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                tp.mul_(self.polyak).add_(p, alpha=1.0 - self.polyak)

    def cycle(self) -> None:
        t0 = time.perf_counter()
        self.store(self.rollout(self.envs, self.episodes, explore=True))
        t1 = time.perf_counter()
        sample = update = 0.0
        for _ in range(self.batches):
            s0 = time.perf_counter()
            batch = self.sample()
            s1 = time.perf_counter()
            self.update(batch)
            sample, update = sample + s1 - s0, update + time.perf_counter() - s1
        s0 = time.perf_counter()
        self.polyak_update()
        update += time.perf_counter() - s0
        for phase, seconds in (("collect", t1 - t0), ("sample", sample), ("update", update)):
            self.times[phase].append(seconds)

    def test(self) -> tuple[float, float]:
        """``(success, success_at_reset)`` of the epoch's ``eval_episodes`` test episodes."""
        ep = self.rollout(self.eval_envs, self.eval_episodes, explore=False)
        return float(ep["success"].mean()), float(ep["at_reset"].double().mean())

    def moved_share(self) -> float:
        """The share of the training episodes since the last call that moved the object."""
        moved, self.moved = torch.cat(self.moved), []
        return float(moved.float().mean())

    NETS = ("actor", "critic", "actor_t", "critic_t", "actor_opt", "critic_opt")

    def checkpoint(self, path: Path, **extra) -> None:
        """Nets, optimisers, normalisers, the stored episodes and the RNG states, atomically
        (``extra``: the caller's counters)."""
        n = min(self.stored, self.size)
        state = dict(
            {name: getattr(self, name).state_dict() for name in self.NETS},
            norm=[vars(self.o_norm), vars(self.g_norm)],
            stored=self.stored,
            resets=self.resets,
            counters=dict(env_steps=self.env_steps, tests=self.tests),
            buffer={k: getattr(self, k)[:n] for k in ("obs", "ag", "g", "u")},
            rng=dict(torch=torch.get_rng_state(), numpy=self.rng.bit_generator.state),
            **extra,
        )
        torch.save(state, path.with_suffix(".tmp"))
        path.with_suffix(".tmp").replace(path)

    def load(self, path: Path) -> dict:
        """Restores what :meth:`checkpoint` wrote; returns the whole state (the counters)."""
        state = torch.load(path, weights_only=False)
        for name in self.NETS:
            getattr(self, name).load_state_dict(state[name])
        for norm, saved in zip((self.o_norm, self.g_norm), state["norm"], strict=True):
            vars(norm).update(saved)
        self.stored, self.resets = state["stored"], state["resets"]
        counters = state.get("counters", {})
        self.env_steps, self.tests = counters.get("env_steps", 0), counters.get("tests", 0)
        n = min(self.stored, self.size)
        for key, value in state["buffer"].items():
            getattr(self, key)[:n] = value
        torch.set_rng_state(state["rng"]["torch"])
        self.rng.bit_generator.state = state["rng"]["numpy"]
        return state

    def close(self) -> None:
        self.envs.close()
        self.eval_envs.close()
        if self.fixed_env is not None:
            self.fixed_env.close()


# ---- as a learner: the reference DDPG + HER curve (issue 14) --------------------------------


def learn(args) -> None:
    """``args.epochs`` epochs of ``args.cycles`` cycles, then ``eval_episodes`` test episodes
    (and every ``--eval-every`` epochs the common evaluation set of ``--fixed-seeds``
    episodes), logged as the recipe's CSV logger does (``out/scalars/<name>.csv``, ``step,value``
    rows at the env step of the epoch's end) and checkpointed; run again to resume."""
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    learner = BareDDPGHER(
        args.env,
        seed=args.seed,
        episodes=args.episodes,
        batches=args.batches,
        batch_size=256,
        buffer_size=1_000_000,
        gamma=1 - 1 / 50,
        horizon=50,
        seeding=args.seeding,
        init=args.init,
    )
    epoch, elapsed = 0, 0.0
    if (out / "checkpoint.pt").is_file():
        state = learner.load(out / "checkpoint.pt")
        epoch, elapsed = state["epoch"], state["elapsed"]
        from run_logs import truncate_csv

        for csv in (out / "scalars").rglob("*.csv"):  # rows logged after it (a kill)
            truncate_csv(csv, state["env_steps"])
    start, first_epoch = time.perf_counter() - elapsed, epoch
    steps_per_epoch = args.cycles * args.episodes * learner.T
    while epoch < args.epochs:
        for _ in range(args.cycles):
            learner.cycle()
        success, at_reset = learner.test()
        epoch += 1
        steps = epoch * steps_per_epoch
        metrics = {
            "test/success": success,
            "test/success_at_reset": at_reset,
            "train/object_moved": learner.moved_share(),
        }
        if args.fixed_seeds and is_eval_epoch(epoch, args.eval_every):
            fixed = learner.test_fixed_set(fixed_eval_seeds(args.fixed_seeds))
            metrics["eval/success"], metrics["eval/success_at_reset"] = fixed
        metrics |= {"time/wall": time.perf_counter() - start, "progress/epoch": epoch}
        log_scalars(out, steps, metrics)
        learner.checkpoint(
            out / "checkpoint.pt", epoch=epoch, env_steps=steps, elapsed=time.perf_counter() - start
        )
        write_summary(out, args, epoch, steps, metrics, started=epoch == first_epoch + 1)
        print(
            f"epoch={epoch} steps={steps} success={success:.3f} "
            f"wall={time.perf_counter() - start:.0f}s",
            flush=True,
        )
    learner.close()


def write_summary(out: Path, args, epoch: int, steps: int, metrics: dict, started: bool) -> None:
    """``out/summary.json`` as ``recipes/experiments.py`` writes it: the commands that ran the
    run (one more at the first epoch of each start: ``started``), ``partial`` until
    ``args.epochs`` are done, then ``finished``."""
    path = out / "summary.json"
    summary = json.loads(path.read_text()) if path.is_file() else {"commands": []}
    if started:
        summary["commands"].append(
            " ".join(["python", "benchmarks/bare_ddpg_her.py", *sys.argv[1:]])
        )
    summary.update(
        status="finished" if epoch >= args.epochs else "partial",
        env=args.env,
        seed=args.seed,
        init=args.init,
        epochs_planned=args.epochs,
        epochs_done=epoch,
        test_success_last=metrics["test/success"],
        env_steps=steps,
        wall_s=metrics["time/wall"],
    )
    path.write_text(json.dumps(summary, indent=2) + "\n")


def log_scalars(out: Path, steps: int, metrics: dict[str, float]) -> None:
    """Appends a ``steps,value`` row to ``out/scalars/<name>.csv`` for each metric."""
    for name, value in metrics.items():
        path = out / "scalars" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as f:
            f.write(f"{steps},{float(value)}\n")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=learn.__doc__)
    parser.add_argument("--env", default="FetchPush-v4")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--cycles", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per cycle")
    parser.add_argument("--batches", type=int, default=40, help="updates per cycle")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--seeding",
        choices=("episode", "recipe"),
        default="episode",
        help="env resets: each seeded, or the recipe's one seeded reset a batch",
    )
    parser.add_argument(
        "--init", choices=INITS, default="xavier", help="layer init: the recipe's or PyTorch's"
    )
    parser.add_argument(
        "--fixed-seeds", type=int, default=50, help="the common evaluation set's episodes; 0: off"
    )
    parser.add_argument("--eval-every", type=int, default=5, help="epochs between those")
    parser.add_argument("--out", required=True, help="logs and checkpoint.pt")
    learn(parser.parse_args())
