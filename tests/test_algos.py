"""algo=td3 and algo=sac (recipes/agent_td3.py, agent_sac.py, learners.py): their losses keep
the HER baselines' tricks, checked against values worked out here from the networks' own layers.
test_recipe.py runs them end to end (FetchReach learning, exact resume)."""

from __future__ import annotations

import math
import sys

import pytest
import torch
from test_recipe import ROOT, compose
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss

sys.path.insert(0, str(ROOT / "recipes"))
import learners  # noqa: E402  (recipes/learners.py)
import utils  # noqa: E402

CPU = torch.device("cpu")


def build(*overrides: str):
    cfg = compose("env=fetch_reach", *overrides)
    env = utils.env_maker(cfg.env)()
    env.set_seed(0)  # one batch for every run: a bf16-vs-fp32 row's error depends on the batch
    actor, policy, normalizers, learner = learners.make_learner(cfg, env, CPU)
    with torch.no_grad():  # as the buffer stores them: no graph
        batch = env.rollout(50, policy, break_when_any_done=False)
    env.close()
    return cfg, actor, normalizers, learner, batch


def layers(module) -> list[torch.nn.Linear]:
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def mlp(linears, x: torch.Tensor) -> torch.Tensor:
    """The recipe's MLP by hand: ReLU between the linear layers."""
    for i, layer in enumerate(linears):
        x = x @ layer.weight.T + layer.bias
        if i < len(linears) - 1:
            x = x.relu()
    return x


def normalised(x, mean, std):
    return ((x.clamp(-200, 200) - mean) / std).clamp(-5, 5)


def by_hand_stats(x: torch.Tensor):
    """The baselines' normaliser after one update with ``x`` (its count starts at 1)."""
    x = x.double().clamp(-200, 200)
    count = 1 + x.shape[0]
    mean = x.sum(0) / count
    std = (x.square().sum(0) / count - mean.square()).clamp_min(0.01**2).sqrt()
    return mean.float(), std.float()


# ---- config ----------------------------------------------------------------------------------


def test_algo_presets_and_their_bad_values():
    sac = compose("env=fetch_reach", "algo=sac")
    exploration = sac.exploration.noise_eps, sac.exploration.random_eps
    assert (sac.optim.action_l2, *exploration) == (0, 0, 0.3)
    assert compose("env=fetch_reach", "algo=td3").optim.action_l2 == 1.0  # as DDPG
    assert compose("env=fetch_reach").algo.name == "ddpg"
    assert compose("env=fetch_reach").run_dir == "runs/fetch_reach/ebp/seed1"
    assert compose("env=fetch_reach", "algo=td3").run_dir == "runs/td3/fetch_reach/ebp/seed1"
    assert compose("env=fetch_reach", "algo=sac", "run_dir=x").run_dir == "x"
    for overrides, message in [
        (["algo=sac", "optim.action_l2=1.0"], "optim.action_l2=1.0: expected 0: SAC's actor"),
        (["algo=td3", "algo.policy_delay=0"], "algo.policy_delay=0: expected an int >= 1"),
        (["algo=sac", "algo.alpha_init=0"], "algo.alpha_init=0: expected a finite number > 0"),
        (["algo=sac", "algo.target_entropy=high"], "algo.target_entropy='high': expected auto"),
        (["algo=ddpg", "algo.name=ppo"], "algo.name='ppo': expected one of"),
        (["precision=fp16"], "precision='fp16': expected one of fp32, bf16"),
        (["compile=yes"], "compile='yes': expected true or false"),
        (["compile_mode=fast"], "compile_mode='fast': expected one of default, reduce-overhead"),
    ]:
        with pytest.raises(ValueError, match=message.replace("(", r"\(")):
            utils.check_config(compose("env=fetch_reach", *overrides))


# ---- precision and compile (every algo's update rule) ---------------------------------------


class MatmulDtypes(TorchDispatchMode):
    """The input dtypes of every matrix product dispatched inside the context."""

    PRODUCTS = {torch.ops.aten.mm, torch.ops.aten.bmm, torch.ops.aten.addmm, torch.ops.aten.baddbmm}

    def __init__(self):
        super().__init__()
        self.dtypes: set[torch.dtype] = set()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket in self.PRODUCTS:
            self.count += 1
            self.dtypes |= {a.dtype for a in args if isinstance(a, torch.Tensor)}
        return func(*args, **(kwargs or {}))


def learners_on_one_batch(algo: str, *variants: list[str]):
    """A learner per list of overrides, all with the same initial nets, and one batch."""
    built = []
    for overrides in variants:
        torch.manual_seed(0)  # the same initial nets (and exploration draws) for every variant
        built.append(build(f"algo={algo}", *overrides))
    return [learner for *_, learner, _ in built], built[0][-1]


def one_update(learner, batch):
    torch.manual_seed(1)  # SAC's draws
    with MatmulDtypes() as products:
        metrics, abs_td = learner.update(batch.clone(), 0)
    return metrics, abs_td, products


@pytest.mark.parametrize("algo", ["ddpg", "td3", "sac"])
def test_bf16_precision_runs_every_matmul_of_the_update_in_bf16_and_keeps_fp32_weights(algo):
    (fp32, bf16), batch = learners_on_one_batch(algo, [], ["precision=bf16"])
    metrics32, td32, products32 = one_update(fp32, batch)
    metrics16, td16, products16 = one_update(bf16, batch)
    assert products32.dtypes == {torch.float32} and products16.dtypes == {torch.bfloat16}
    assert products16.count == products32.count >= 20  # forward and backward products alike
    assert {p.dtype for p in bf16.loss_module.parameters()} == {torch.float32}
    assert {v.dtype for v in (*metrics16.values(), td16)} == {torch.float32}
    # bf16 keeps 8 bits of mantissa: the same update to within a few per cent, not bit for bit
    assert not torch.equal(td16, td32)
    torch.testing.assert_close(td16, td32, rtol=0.1, atol=0.02)  # SAC: one row 7.5 % off
    torch.testing.assert_close(
        metrics16["loss_critic"], metrics32["loss_critic"], rtol=0.05, atol=0
    )


@pytest.mark.slow
def test_compiled_ddpg_update_trains_the_nets_as_the_eager_update():
    from torch._dynamo.utils import counters

    (eager, compiled), batch = learners_on_one_batch("ddpg", [], ["compile=true"])
    assert compiled._rule is not learners.ddpg_update and eager._rule is learners.ddpg_update
    initial = {k: v.clone() for k, v in eager.loss_module.state_dict().items()}
    graphs = counters["stats"]["unique_graphs"]
    eager.update(batch.clone(), 0)
    assert counters["stats"]["unique_graphs"] == graphs  # eager compiles nothing
    eager.loss_module.load_state_dict(initial)  # back to the initial nets
    eager.optimizer.load_state_dict(compiled.optimizer.state_dict())  # fresh Adam state
    for learner in (eager, compiled):
        for step in range(3):
            metrics, abs_td = learner.update(batch.clone(), step)
        learner.last = metrics, abs_td
    assert counters["stats"]["unique_graphs"] > graphs  # the compiled rule made graphs
    trained, trained_c = eager.loss_module.state_dict(), compiled.loss_module.state_dict()
    assert trained.keys() == trained_c.keys()  # the checkpoint's layout does not change
    for key in trained:
        torch.testing.assert_close(trained_c[key], trained[key], rtol=1e-4, atol=1e-5)
    moved = [k for k in trained if k.endswith("weight") and not torch.equal(trained[k], initial[k])]
    assert len(moved) >= 8  # actor and critic layers were trained (the targets move per cycle)
    (metrics, abs_td), (metrics_c, abs_td_c) = eager.last, compiled.last
    assert set(metrics_c) == set(metrics)
    torch.testing.assert_close(abs_td_c, abs_td, rtol=1e-4, atol=1e-5)


# ---- TD3 ----------------------------------------------------------------------------------


def test_td3_target_is_the_clipped_min_of_the_twin_targets_with_clipped_noise():
    cfg, actor, normalizers, learner, batch = build("algo=td3")
    loss = learner.loss_module
    assert (loss.policy_noise, loss.noise_clip) == (0.2, 0.5)  # times max_u = 1
    batch["next", "reward"] = torch.full_like(batch["next", "reward"], 10.0)
    _, out = loss.value_loss(batch.clone())
    assert out["target_value"].max() == 0  # clipped to [-1/(1-γ), 0]
    batch["next", "reward"] = torch.full_like(batch["next", "reward"], -1e4)
    _, out = loss.value_loss(batch.clone())
    assert out["target_value"].min() == pytest.approx(-1 / (1 - cfg.env.gamma)) == -50

    # by hand: r + γ·min_k Q'_k(s', clip(π'(s') + clip(ε, ±0.5), ±1)), with ε the loss's draw
    batch["next", "reward"] = -torch.rand_like(batch["next", "reward"]) * 0.1
    torch.manual_seed(3)
    _, out = loss.value_loss(batch.clone())
    torch.manual_seed(3)
    noise = (torch.randn_like(batch["action"]) * 0.2).clamp(-0.5, 0.5)
    obs = normalised(batch["next", "observation"], normalizers[0].mean, normalizers[0].std)
    goal = normalised(batch["next", "desired_goal"], normalizers[1].mean, normalizers[1].std)
    target_actor = loss.target_actor_network_params
    with target_actor.to_module(actor):
        next_action = actor(batch["next"].clone())["action"]
    next_action = (next_action + noise).clamp(-1, 1)
    qs = []
    for k in range(2):
        with loss.target_qvalue_network_params[k].to_module(loss.qvalue_network):
            linears = layers(loss.qvalue_network)
            qs.append(mlp(linears, torch.cat([obs, goal, next_action], -1)))
    expected = (batch["next", "reward"] + cfg.env.gamma * torch.minimum(*qs)).clamp(-50, 0)
    torch.testing.assert_close(out["target_value"], expected.squeeze(-1))


def test_td3_actor_loss_reads_the_first_critic_and_adds_the_action_penalty():
    _, actor, _, learner, batch = build("algo=td3", "optim.action_l2=0.5")
    loss = learner.loss_module
    out, meta = loss.actor_loss(batch.clone())
    with torch.no_grad():
        td = actor(batch.select("observation", "desired_goal").clone())
        with loss.qvalue_network_params[0].to_module(loss.qvalue_network):
            q1 = loss.qvalue_network(td)["state_action_value"]
        expected = -q1.mean() + 0.5 * (td["action"] ** 2).mean()
    torch.testing.assert_close(out.detach(), expected)
    torch.testing.assert_close(meta["action_penalty"], (td["action"] ** 2).mean())


@pytest.mark.parametrize(
    "compiled", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["eager", "compile"]
)
def test_td3_updates_the_actor_every_policy_delay_updates_and_the_critics_every_update(compiled):
    """Also under ``compile=true``: the compiled rule must not freeze the first update's branch."""
    cfg, actor, _, learner, batch = build("algo=td3", "algo.policy_delay=3", f"compile={compiled}")
    loss = learner.loss_module
    actor_weight = loss.actor_network_params.flatten_keys()["module.2.module.0.weight"]
    critic_weight = loss.qvalue_network_params.flatten_keys()["module.3.module.0.weight"]
    moved = []
    for step in range(7):
        a, c = actor_weight.clone(), critic_weight.clone()
        metrics, abs_td = learner.update(batch.clone(), step)
        moved.append((not torch.equal(a, actor_weight), not torch.equal(c, critic_weight)))
        assert ("loss_actor" in metrics) == (step % 3 == 0)
        assert abs_td.shape == (50,) and (abs_td >= 0).all()
    assert moved == [(True, True), (False, True), (False, True)] * 2 + [(True, True)]
    assert critic_weight.shape[0] == 2  # twin critics, stacked


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_critics_and_targets_read_the_live_normaliser_statistics(algo):
    """The loss stacks a copy of the critics per critic; a normaliser update after the loss was
    built must still reach every copy, online and target (checked by hand)."""
    _, _, normalizers, learner, batch = build(f"algo={algo}")
    loss = learner.loss_module
    obs_normalizer, goal_normalizer = normalizers
    data = batch["observation"] * 3 + 1
    goals = batch["desired_goal"] - 2
    obs_normalizer.update(data)
    goal_normalizer.update(goals)
    obs_mean, obs_std = by_hand_stats(data)
    goal_mean, goal_std = by_hand_stats(goals)
    x = torch.cat(
        [
            normalised(batch["observation"], obs_mean, obs_std),
            normalised(batch["desired_goal"], goal_mean, goal_std),
            batch["action"],  # max_u = 1
        ],
        -1,
    )
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        for k in range(2):
            with params[k].to_module(loss.qvalue_network):
                expected = mlp(layers(loss.qvalue_network), x)
                got = loss.qvalue_network(batch.clone())["state_action_value"]
            torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    assert not [
        k for k, v in loss.qvalue_network_params.items(True, True) if v.ndim and "mean" in str(k)
    ]


# ---- SAC ----------------------------------------------------------------------------------


def test_sac_actor_is_a_tanh_gaussian_and_tests_with_its_mean():
    _, actor, normalizers, learner, batch = build("algo=sac")
    loss = learner.loss_module
    assert loss.target_entropy == -4  # auto: -action_dim
    assert loss.log_alpha.exp().item() == pytest.approx(0.1)
    td = batch.select("observation", "desired_goal").clone()
    obs, goal = (
        n(td[k]) for n, k in zip(normalizers, ["observation", "desired_goal"], strict=True)
    )
    with torch.no_grad():
        out = mlp(layers(actor), torch.cat([obs, goal], -1))
        loc, scale_param = out.chunk(2, -1)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = actor(td.clone())["action"]
        torch.testing.assert_close(action, torch.tanh(loc))
        with set_exploration_type(ExplorationType.RANDOM):
            draws = torch.stack([actor(td.clone())["action"] for _ in range(400)])
    assert draws.abs().max() < 1 and not torch.equal(draws[0], draws[1])
    # u = atanh(a) ~ N(loc, scale²), scale = softplus(x + b) + 0.01 with softplus(b) = 0.99
    u = torch.atanh(draws.clamp(-1 + 1e-6, 1 - 1e-6))
    scale = torch.nn.functional.softplus(scale_param + math.log(math.exp(0.99) - 1)) + 0.01
    z = ((u - loc) / scale).flatten()
    assert abs(z.mean().item()) < 0.05 and abs(z.std().item() - 1) < 0.05


def _sac_losses(forward, loss, batch):
    torch.manual_seed(3)  # the same draws of a' and ã
    out = forward(batch)
    params = [p for p in loss.parameters() if p.requires_grad]
    total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    return out, batch["td_error"], torch.autograd.grad(total, params, allow_unused=True)


def _assert_tensor_path_equals_saclosss_forward(loss, batch):
    ours = _sac_losses(loss, loss, batch.clone())
    theirs = _sac_losses(lambda td: SACLoss.forward(loss, td), loss, batch.clone())
    assert set(ours[0].keys()) == set(theirs[0].keys())
    for key in theirs[0].keys():
        assert torch.equal(ours[0][key], theirs[0][key]), key
    assert torch.equal(ours[1], theirs[1])  # |δ|, PER's priorities
    assert sum(g is not None for g in ours[2]) == 17  # actor 8, stacked critics 8, log α
    pairs = zip(ours[2], theirs[2], strict=True)
    assert all((x is None and y is None) or torch.equal(x, y) for x, y in pairs)


def test_sac_tensor_path_computes_saclosss_own_losses_bit_for_bit():
    """HERSACLoss.forward calls its networks as functions of tensors; SACLoss.forward runs the
    TensorDict modules. Same losses, α, entropy, |δ| and gradients, bit for bit, with PER
    weights: on a fresh loss, after an update, a soft update and a normaliser update, after
    loading another loss's state dict, and in float64."""
    cfg, _, normalizers, learner, batch = build("algo=sac", "sampler=per")
    loss = learner.loss_module
    batch["next", "reward"] = -(torch.arange(batch.numel()) % 3 == 0).float().unsqueeze(-1)
    batch["priority_weight"] = torch.linspace(0.2, 1.0, batch.numel())
    _assert_tensor_path_equals_saclosss_forward(loss, batch)

    learner.update(batch.clone(), 0)
    learner.target_updater.step()
    normalizers[0].update(batch["observation"] * 2.5 - 0.7)
    normalizers[1].update(batch["desired_goal"] + 0.3)
    _assert_tensor_path_equals_saclosss_forward(loss, batch)

    other = build("algo=sac", "sampler=per")[3].loss_module
    with torch.no_grad():
        for param in other.parameters():
            param.add_(torch.randn_like(param) * 0.1)
    torch.manual_seed(4)
    before = loss(batch.clone())["loss_qvalue"]
    loss.load_state_dict(other.state_dict())
    torch.manual_seed(4)
    after = loss(batch.clone())["loss_qvalue"]
    torch.manual_seed(4)
    assert not torch.equal(after, before) and torch.equal(
        after, other(batch.clone())["loss_qvalue"]
    )
    _assert_tensor_path_equals_saclosss_forward(loss, batch)
    loss.double()  # new tensors in the loss: the actor is bound again, to them
    double = batch.apply(lambda x: x.double() if x.is_floating_point() else x)
    _assert_tensor_path_equals_saclosss_forward(loss, double)


def test_sac_loss_runs_saclosss_own_forward_where_the_tensor_path_does_not_apply():
    """A [T, B] batch (the twin critics' matmul would pair T with the critics) and
    skip_done_states: the same numbers as SACLoss.forward, bit for bit."""
    *_, learner, batch = build("algo=sac")
    loss = learner.loss_module
    two_d = batch.reshape(2, 25)
    ours = _sac_losses(loss, loss, two_d.clone())
    theirs = _sac_losses(lambda td: SACLoss.forward(loss, td), loss, two_d.clone())
    assert ours[1].shape == (2, 25) and torch.equal(ours[1], theirs[1])
    assert all(torch.equal(ours[0][k], theirs[0][k]) for k in theirs[0].keys())
    loss.skip_done_states = True
    batch["next", "done"][[9, 29]] = True
    assert not loss._tensor_path_applies(batch)
    _assert_tensor_path_equals_saclosss_forward(loss, batch)


def test_sac_importance_weights_weight_the_critic_loss_only():
    *_, learner, batch = build("algo=sac", "sampler=per")
    loss = learner.loss_module
    torch.manual_seed(0)
    plain = loss(batch.clone())
    weighted = batch.clone()
    weighted["priority_weight"] = torch.full((batch.numel(),), 0.25)
    torch.manual_seed(0)
    out = loss(weighted)
    torch.testing.assert_close(out["loss_qvalue"], 0.25 * plain["loss_qvalue"])
    torch.testing.assert_close(out["loss_actor"], plain["loss_actor"])
    torch.testing.assert_close(out["loss_alpha"], plain["loss_alpha"])


def test_sac_update_returns_the_losses_priorities_and_moves_the_temperature():
    *_, learner, batch = build("algo=sac")
    loss = learner.loss_module
    torch.manual_seed(1)
    expected_td = learner.abs_td_error(batch.clone())  # |δ| before the step, same draws
    torch.manual_seed(1)
    log_alpha = loss.log_alpha.detach().clone()
    metrics, abs_td = learner.update(batch.clone(), 0)
    torch.testing.assert_close(abs_td, expected_td)
    assert set(metrics) == {"loss_actor", "loss_critic", "alpha", "entropy"}
    # one Adam step of lr 1e-3 moves log α by ≈ 1e-3, down where the entropy is above target
    step = (loss.log_alpha.detach() - log_alpha).item()
    assert abs(step) == pytest.approx(1e-3, rel=1e-2)
    assert (step < 0) == (metrics["entropy"].item() > loss.target_entropy.item())


def test_energy_td_correlation_of_each_algo_is_its_learners_abs_td_error():
    """The analysis scores the buffer's trajectories with the learner's |δ| (TD3's noise and
    SAC's actions drawn from the caller's RNG state, forked): per-trajectory means of the
    learner's own scores of the same rows in the same order, and the RNG left as it was."""
    from torchrl_ebp.analysis import energy_td_correlation

    for algo in ("ddpg", "td3", "sac"):
        cfg, _, _, learner, batch = build(f"algo={algo}")
        rb = utils.make_replay_buffer(cfg, utils.make_reward_fn(cfg.env))
        batch["collector", "traj_ids"] = torch.arange(50) // 25
        batch["next", "done"][[24, 49]] = True
        batch["achieved_goal"][25:] += 0.05  # the two trajectories' energies differ
        rb.extend(utils.make_energy(cfg.env)(batch))
        state = torch.get_rng_state()
        out = energy_td_correlation(rb, learner.abs_td_error, generator=torch.Generator())
        assert torch.equal(torch.get_rng_state(), state), algo  # scoring drew from a fork
        assert out["trajectories"] == 2, algo
        stored = rb.storage[torch.arange(50)]
        energy = stored["next", "trajectory_energy"][[24, 49]].reshape(-1)
        first = 0 if out["energy"][0] == energy[0] else 1  # the order the analysis scored in
        rows = torch.cat([torch.arange(25) + 25 * first, torch.arange(25) + 25 * (1 - first)])
        with torch.random.fork_rng(devices=[]):
            abs_td = learner.abs_td_error(stored[rows])
        expected = torch.stack([abs_td[:25].mean(), abs_td[25:].mean()]).double()
        torch.testing.assert_close(out["abs_td_error"], expected, rtol=1e-5, atol=0), algo


def test_td3_importance_weights_weight_the_twin_critic_loss_only():
    *_, learner, batch = build("algo=td3", "sampler=per")
    loss = learner.loss_module
    weights = torch.linspace(0.1, 1.0, batch.numel())
    weighted = batch.clone()
    weighted["priority_weight"] = weights
    torch.manual_seed(0)
    plain_critic, meta = loss.value_loss(batch.clone())
    torch.manual_seed(0)
    critic, _ = loss.value_loss(weighted)
    by_hand = (weights * meta["td_error"].detach().sum(0)).mean()  # mean(w·Σ_k δ_k²)
    torch.testing.assert_close(critic, by_hand)
    torch.testing.assert_close(plain_critic, meta["td_error"].detach().sum(0).mean())
    torch.testing.assert_close(loss.actor_loss(weighted)[0], loss.actor_loss(batch.clone())[0])


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_the_optimiser_trains_every_loss_parameter_and_nothing_else(algo):
    *_, learner, _ = build(f"algo={algo}")
    trained = [p for group in learner.optimizer.param_groups for p in group["params"]]
    assert {id(p) for p in trained} == {id(p) for p in learner.loss_module.parameters()}
    assert len(trained) == len({id(p) for p in trained})
    assert all(isinstance(p, torch.nn.Parameter) for p in trained)
    shapes = {tuple(p.shape) for p in learner.loss_module.qvalue_network_params.values(True, True)}
    assert (2, 256, 256) in shapes  # the twin critics' stacked hidden layers


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("algo", ["ddpg", "td3", "sac"])
def test_learner_updates_and_acts_on_cuda(algo):
    cfg = compose("env=fetch_reach", f"algo={algo}")
    env = utils.env_maker(cfg.env)()
    cuda = torch.device("cuda")
    actor, policy, normalizers, learner = learners.make_learner(cfg, env, cuda)
    with torch.no_grad():
        batch = env.rollout(50, break_when_any_done=False).to(cuda)  # random actions
    env.close()
    normalizers[0].update(batch["observation"])
    metrics, abs_td = learner.update(batch.clone(), 0)
    assert abs_td.device.type == "cuda" and abs_td.shape == (50,)
    assert all(value.device.type == "cuda" for value in metrics.values())
    learner.target_updater.step()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(batch.select("observation", "desired_goal"))["action"]
    assert action.device.type == "cuda" and action.abs().max() <= 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("algo, sampler", [("ddpg", "ebp"), ("sac", "uniform")])
def test_recipe_with_learner_and_buffer_on_cuda_resumes_exactly(tmp_path, algo, sampler):
    """``device=cuda buffer_device=cuda``: batches are drawn, relabeled and learned from on the
    GPU; a run stopped after epoch 1 and resumed logs what an unstopped run logs."""
    from test_recipe import TINY, run, scalar

    args = ["env=fetch_reach", f"algo={algo}", f"sampler={sampler}", "device=cuda"]
    args += ["buffer_device=cuda", *TINY]
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert run(*args, "epochs=2", f"run_dir={whole}").returncode == 0
    assert run(*args, "epochs=1", f"run_dir={part}").returncode == 0
    resumed = run(*args, "epochs=2", f"resume={part}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for name in ("test/success", "train/loss_critic", "train/loss_actor", "buffer/energy_mean"):
        assert scalar(part, name) == scalar(whole, name), name


@pytest.mark.parametrize("algo", ["ddpg", "td3", "sac"])
@pytest.mark.parametrize("init", ["xavier", "default"])
def test_network_init_reaches_every_layer_of_every_learner(algo, init):
    """Every weight and bias the loss holds (actor, critics, the twin critics' stacked copies,
    the DDPG targets), output layers included: Glorot-uniform weights in ±sqrt(6 / (in + out))
    and zero biases, or nn.Linear's own U(±1 / sqrt(in)) for both; a layer of >= 256 weights
    reaches past 0.9 of its bound (0.9^256 ~ 2e-12 of missing it by chance). FetchReach: the
    actor's first layer has 10 + 3 inputs, bounds sqrt(6 / 269) = 0.1494 or 1 / sqrt(13) =
    0.2774."""
    cfg = compose("env=fetch_reach", f"algo={algo}", f"network.init={init}")
    env = utils.env_maker(cfg.env)()
    torch.manual_seed(0)
    _, _, _, learner = learners.make_learner(cfg, env, CPU)
    env.close()
    tensors = dict(learner.loss_module.state_dict())
    weights = {k: v for k, v in tensors.items() if k.endswith("weight") and v.ndim >= 2}
    assert len(weights) >= 8  # actor and critic(s), 4 layers each, and their targets or copies
    first = {round(float(w.abs().max()), 4) for w in weights.values() if w.shape[-1] == 13}
    assert first and max(first) <= (0.1494 if init == "xavier" else 0.2774) + 1e-4
    for key, weight in weights.items():
        fan_out, fan_in = weight.shape[-2:]
        bound = math.sqrt(6 / (fan_in + fan_out)) if init == "xavier" else 1 / math.sqrt(fan_in)
        top = float(weight.abs().max())
        assert top <= bound * (1 + 1e-5), (key, top, bound)
        if fan_in * fan_out >= 256:
            assert top > 0.9 * bound, (key, top, bound)
        bias = tensors[key.removesuffix("weight") + "bias"]
        if init == "xavier":
            assert float(bias.abs().max()) == 0.0, key
        else:
            assert 0 < float(bias.abs().max()) <= bound * (1 + 1e-5), key
