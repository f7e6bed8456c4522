"""recipes/tensor_networks.py: the actors and critics as functions of tensors are the
``TensorDictSequential``s of ``agent.py`` and ``agent_sac.py``, bit for bit, and another layout
is refused."""

from __future__ import annotations

import math
import sys

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from test_recipe import ROOT
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhModule

sys.path.insert(0, str(ROOT / "recipes"))
import agent  # noqa: E402
import agent_sac  # noqa: E402
from tensor_networks import (  # noqa: E402
    TensorActor,
    TensorCritic,
    TensorGaussianActor,
    TensorTwinCritics,
    read,
)

from torchrl_ebp.normalizers import RunningNormalizer  # noqa: E402


def normalizers(obs_dim=5, goal_dim=3):
    obs, goal = RunningNormalizer(obs_dim), RunningNormalizer(goal_dim)
    torch.manual_seed(0)
    obs.update(torch.randn(64, obs_dim) * 3 + 2)  # non-trivial statistics
    goal.update(torch.randn(64, goal_dim) * 0.5 - 1)
    return obs, goal


def actor_of(spec: Bounded, norms) -> TensorDictSequential:
    """``agent.make_actor``'s layout on a hand-made action spec."""
    torch.manual_seed(1)
    return TensorDictSequential(
        *agent.normalize_modules(norms),
        TensorDictModule(
            MLP(in_features=8, out_features=2, num_cells=[16, 16]),
            in_keys=["observation_norm", "desired_goal_norm"],
            out_keys=["action_param"],
        ),
        TanhModule(in_keys=["action_param"], out_keys=["action"], spec=spec),
        selected_out_keys=["action"],
    )


def batch(n=32):
    torch.manual_seed(2)
    return TensorDict(
        {
            "observation": torch.randn(n, 5) * 4,
            "desired_goal": torch.randn(n, 3),
            "action": torch.rand(n, 2) * 2 - 1,
            "next": {"observation": torch.randn(n, 5), "desired_goal": torch.randn(n, 3)},
        },
        batch_size=[n],
    )


@pytest.mark.parametrize("low, high", [(-1.0, 1.0), (-2.0, 3.0)])
def test_tensor_actor_is_the_sequential_actor_bit_for_bit(low, high):
    """Also on a bound other than [-1, 1] (TanhModule's rescale ``low + (high-low)(t+1)/2``)."""
    spec = Bounded(low, high, shape=(2,))
    actor = actor_of(spec, normalizers())
    data = batch()
    expected = actor(data.select("observation", "desired_goal").clone())["action"]
    got = TensorActor(actor)(*read(data, ("observation", "desired_goal")))
    assert torch.equal(got, expected)
    # independently: the midpoint plus the half-width times tanh of the MLP's output
    td = data.select("observation", "desired_goal").clone()
    for module in actor.module[:3]:
        td = module(td)
    mid, half = (low + high) / 2, (high - low) / 2
    torch.testing.assert_close(got, mid + half * td["action_param"].tanh())


def test_tensor_critic_is_the_sequential_critic_bit_for_bit():
    class Env:  # what make_critic reads of an env: max_u = 1.5 (the critic reads a / 1.5)
        action_spec_unbatched = Bounded(-1.5, 1.5, shape=(2,))

    cfg = OmegaConf.create({"network": {"hidden": [16, 16]}})
    critic = agent.make_critic(cfg, Env(), normalizers(), torch.device("cpu"))
    data = batch()
    expected = critic(data.select("observation", "desired_goal", "action").clone())
    tensor_critic = TensorCritic(critic)
    assert tensor_critic.in_keys == ("observation", "desired_goal", "action")
    got = tensor_critic(*read(data, tensor_critic.in_keys))
    assert torch.equal(got, expected["state_action_value"]) and got.shape == (32, 1)


def test_read_detaches_and_reads_the_next_step():
    data = batch()
    data["observation"] = data["observation"].requires_grad_()
    obs, goal = read(data, ("observation", "desired_goal"), next_step=True)
    assert torch.equal(obs, data["next", "observation"]) and not obs.requires_grad
    (now,) = read(data, ("observation",))
    assert torch.equal(now, data["observation"]) and not now.requires_grad
    del data["next", "desired_goal"]
    with pytest.raises(KeyError, match=r"from batch\[.next.\]: desired_goal missing"):
        read(data, ("observation", "desired_goal"), next_step=True)


def test_tensor_actor_reads_the_bounds_the_tanh_module_holds_now():
    """A moved or cast actor (new buffer tensors) is seen without rebuilding the path."""
    actor = actor_of(Bounded(-2.0, 3.0, shape=(2,)), normalizers())
    path = TensorActor(actor)
    actor.double()
    data = batch().apply(lambda x: x.double())
    expected = actor(data.select("observation", "desired_goal").clone())["action"]
    got = path(*read(data, ("observation", "desired_goal")))
    assert got.dtype == torch.float64 and torch.equal(got, expected)


def test_another_layout_is_refused_naming_what_it_found():
    norms = normalizers()
    actor = actor_of(Bounded(-1.0, 1.0, shape=(2,)), norms)
    longer = TensorDictSequential(
        *actor.module, TensorDictModule(torch.nn.Identity(), ["action"], ["x"])
    )
    with pytest.raises(
        TypeError, match=r"the actor is not agent.py's layout .*got \[TensorDictModule, "
    ):
        TensorActor(longer)
    with pytest.raises(TypeError, match="the critic is not agent.py's layout"):
        TensorCritic(actor)  # an actor is not a critic
    clamped = actor_of(Bounded(-1.0, 1.0, shape=(2,)), norms)
    clamped.module[3].clamp = True
    with pytest.raises(TypeError, match="TanhModule is not agent.py's"):
        TensorActor(clamped)


def sac_critic_of(norms, seed: int) -> TensorDictSequential:
    class Env:  # what make_critic reads of an env: max_u = 1.5
        action_spec_unbatched = Bounded(-1.5, 1.5, shape=(2,))

    torch.manual_seed(seed)
    cfg = OmegaConf.create({"network": {"hidden": [16, 16]}})
    return agent.make_critic(cfg, Env(), norms, torch.device("cpu"), own_stats=False)


def gaussian_actor_of(spec: Bounded, norms) -> ProbabilisticActor:
    """``agent_sac.make_sac_actor`` on a hand-made action spec."""

    class Env:  # what make_sac_actor reads of an env
        action_spec_unbatched = spec

    torch.manual_seed(3)
    cfg = OmegaConf.create({"network": {"hidden": [16, 16]}})
    return agent_sac.make_sac_actor(cfg, Env(), norms, torch.device("cpu"))


def test_tensor_gaussian_actor_draws_the_sequential_actors_action_and_scores_it():
    """Bounds [−2, 3]: the same draw as the ProbabilisticActor for the same random state, and,
    worked out here from the actor's own (μ, σ) and the standard normal ε of that state:
    ``u = μ + σ·ε``, ``a = 0.5 + 2.5·tanh(u)``, ``log π(a) = Σ log N(u; μ, σ) − Σ log(2.5·(1 −
    tanh²u))``."""
    actor = gaussian_actor_of(Bounded(-2.0, 3.0, shape=(2,)), normalizers())
    data = batch()
    path = TensorGaussianActor(actor)
    assert path.in_keys == ("observation", "desired_goal")
    torch.manual_seed(7)
    action, log_prob = path(*read(data, path.in_keys))
    torch.manual_seed(7)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(data.select("observation", "desired_goal").clone())
    assert torch.equal(action, out["action"]) and log_prob.shape == (32,)
    assert set(out.keys()) == {"observation", "desired_goal", "action"}  # as DDPG's actor
    assert ((action > -2) & (action < 3)).all() and not torch.equal(action[0], action[1])
    torch.manual_seed(7)
    eps = torch.empty(32, 2).normal_()  # the draw of torch.distributions.Normal.rsample
    params = actor.get_dist_params(data.select("observation", "desired_goal").clone())
    loc, scale = params["loc"].double(), params["scale"].double()
    u = loc + scale * eps.double()
    torch.testing.assert_close(action.double(), 0.5 + 2.5 * torch.tanh(u), rtol=0, atol=1e-5)
    log_normal = -0.5 * eps.double() ** 2 - scale.log() - 0.5 * math.log(2 * math.pi)
    expected = (log_normal - torch.log(2.5 * (1 - torch.tanh(u) ** 2))).sum(-1)
    torch.testing.assert_close(log_prob.double(), expected, rtol=1e-5, atol=1e-4)
    with pytest.raises(TypeError, match="the SAC actor is not agent.py's layout"):
        TensorGaussianActor(actor_of(Bounded(-1.0, 1.0, shape=(2,)), normalizers()))


@pytest.mark.parametrize("low, high", [(-1.0, 1.0), (-2.0, 3.0)])
def test_tanh_gaussian_draw_and_log_prob_are_tanhnormals_own_with_their_gradients(low, high):
    """The written-out draw and log-prob: the action, log π and the gradients of both with
    respect to every actor parameter equal ``TanhNormal.rsample_and_log_prob`` on the actor's
    own distribution (what ``SACLoss`` scores), bit for bit; with the bounds' affine part
    (``[-2, 3]``) and without it (``[-1, 1]``)."""
    actor = gaussian_actor_of(Bounded(low, high, shape=(2,)), normalizers())
    data, path = batch(), TensorGaussianActor(actor)
    params = [p for p in actor.parameters() if p.requires_grad]
    assert len(params) == 6  # three linear layers

    def drawn(draw):
        torch.manual_seed(11)
        action, log_prob = draw()
        weights = torch.linspace(-1.0, 2.0, action.numel()).reshape(action.shape)
        total = (action * weights).sum() + (log_prob * torch.linspace(0.5, 1.5, 32)).sum()
        return action, log_prob, torch.autograd.grad(total, params)

    ours = drawn(lambda: path(*read(data, path.in_keys)))
    theirs = drawn(lambda: actor.get_dist(data.clone()).rsample_and_log_prob())
    assert torch.equal(ours[0], theirs[0]) and torch.equal(ours[1], theirs[1])
    assert all(map(torch.equal, ours[2], theirs[2]))
    assert not torch.equal(ours[1][0], ours[1][1])  # a log-prob per row


def test_gaussian_actor_of_another_distribution_is_refused_by_name():
    actor = gaussian_actor_of(Bounded(-1.0, 1.0, shape=(2,)), normalizers())
    actor.module[-1].distribution_kwargs["tanh_loc"] = True
    expected = r"not agent_sac.py's TanhNormal.*\['high', 'low', 'tanh_loc'\]"
    with pytest.raises(TypeError, match=expected):
        TensorGaussianActor(actor)


def test_tensor_twin_critics_are_the_critic_under_each_parameter_set():
    """Two parameter sets of SAC's critic (reading the actor's normalisers) under vmap: each
    slice is the ``TensorDictSequential`` run with that set swapped in."""
    norms = normalizers()
    critic, other = (sac_critic_of(norms, seed) for seed in (0, 9))
    stacked = TensorDict.from_modules(critic, other, as_module=True)
    data = batch()
    twins = TensorTwinCritics(critic)
    q = twins(stacked.data, *read(data, twins.in_keys))
    assert q.shape == (2, 32, 1) and not torch.equal(q[0], q[1])
    for k in range(2):
        with stacked.data[k].to_module(critic):
            expected = critic(data.select(*twins.in_keys).clone())["state_action_value"]
        torch.testing.assert_close(q[k], expected, rtol=1e-6, atol=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # precision=bf16: the bias adds promote
        q16 = twins(stacked.data, *read(data, twins.in_keys))
        obs, goal = norms[0](data["observation"]), norms[1](data["desired_goal"])
        h = torch.cat([obs, goal, data["action"] / 1.5], -1)  # the critic's rescale by max_u
        for i in range(3):  # out of place, as vmap's linear
            layer = stacked.data.get(("module", "3", "module")).get(str(2 * i))
            h = torch.matmul(h, layer["weight"].mT) + layer["bias"].unsqueeze(-2)
            h = h.relu() if i < 2 else h
    assert q16.dtype == torch.float32 and torch.equal(q16, h)
    critic.module[3].module[1] = torch.nn.LayerNorm(16)  # a layer with state, in place of a ReLU
    with pytest.raises(TypeError, match="the critic's MLP holds a LayerNorm"):
        TensorTwinCritics(critic)
