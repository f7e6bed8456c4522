"""The TorchRL env of a gymnasium-robotics goal task, with the streaming trajectory energy.

It lives in the package, not in a recipe, because collector workers rebuild the env from a
pickled ``functools.partial(make_goal_env, ...)``: processes of ``MultiSyncCollector`` and Ray
actors on other machines can import ``torchrl_ebp`` (installed on every node), but not a
recipe's script folder.
"""

# ruff: noqa: E402  (MuJoCo is imported before torchrl, see below)
from __future__ import annotations

import os

__all__ = ["ChainSeededVectorEnv", "UnknownEnvError", "float32_observations", "make_goal_env"]

INSTALL_HINT = (
    "install the simulator stack pinned in pyproject.toml: pip install 'mujoco>=3.3,<3.4' "
    "gymnasium-robotics==1.4.2"
)
GL_HINT = (
    "MuJoCo could not set up its OpenGL backend (MUJOCO_GL={gl!r}). Training renders nothing: "
    "unset MUJOCO_GL, or install the backend's system libraries (egl: libegl1, osmesa: "
    "libosmesa6; glfw needs a display)."
)
try:  # before torchrl, which imports MuJoCo too: a broken install or GL backend fails here
    import mujoco  # noqa: F401
except ModuleNotFoundError:
    pass  # make_goal_env says that the tasks need it
except Exception as err:
    gl = os.environ.get("MUJOCO_GL")
    raise RuntimeError(
        f"MuJoCo failed to import: {type(err).__name__}: {err}. "
        + (INSTALL_HINT if gl is None else GL_HINT.format(gl=gl))
    ) from err

import functools

import numpy as np
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, GymWrapper, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from torchrl_ebp._compat import next_seed
from torchrl_ebp.presets import energy_preset
from torchrl_ebp.transforms import TrajectoryEnergy


class UnknownEnvError(ValueError):
    """``env_id`` is not a registered gymnasium env."""


def make_goal_env(
    env_id: str, energy: dict | None = None, *, stream_energy: bool = True, num_envs: int = 1
) -> EnvBase:
    """The gymnasium env ``env_id`` in a TorchRL ``GymWrapper``, with ``is_success`` read from
    the info dict, float32 observations and the streaming trajectory energy (``("next",
    "transition_energy")``, ``("next", "trajectory_energy")``, see
    :class:`~torchrl_ebp.TrajectoryEnergy`) in a ``TransformedEnv``.

    The observations are cast to float32 inside gymnasium (:func:`float32_observations`), not by
    a ``DoubleToFloat`` transform: the same values, keys and specs (both round to nearest), one
    TorchRL transform less per step (``docs/benchmarks.md``).

    Args:
        env_id: a gymnasium-robotics id, e.g. ``"FetchPush-v4"``.
        energy: ``TrajectoryEnergy`` keyword arguments; defaults to ``energy_preset(env_id)``.
        stream_energy: ``False`` leaves the energy out (the ``GymWrapper`` itself is returned),
            for a pipeline that computes it on the collected episodes
            (``TrajectoryEnergy(**energy)(batch)``, about 0.3 ms less per env step; the numbers
            agree to float tolerance).
        num_envs: ``N > 1`` steps ``N`` copies of the task in one gymnasium ``SyncVectorEnv``
            (batch size ``[N]``, TorchRL's resets: ``AutoresetMode.DISABLED``), seeded as a
            ``SerialEnv`` of ``N`` of them seeds its envs (:class:`ChainSeededVectorEnv`): the
            same episodes as that ``SerialEnv``, with one TorchRL step for all ``N``.

    Simulator problems (no MuJoCo, a broken GL backend) raise ``RuntimeError`` with a hint; an
    unknown id raises :class:`UnknownEnvError`.
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"make_goal_env: num_envs={num_envs!r}; expected an int >= 1.")
    env = _gym_wrapper(env_id, num_envs)
    batch = () if num_envs == 1 else (num_envs,)
    spec = {"is_success": Unbounded(batch)}  # float32, as TorchRL's default for one env
    env.set_info_dict_reader(default_info_dict_reader(["is_success"], spec=spec))
    if not stream_energy:
        return env
    energy = energy_preset(env_id, env) if energy is None else energy
    return TransformedEnv(env, TrajectoryEnergy(**energy))


class ChainSeededVectorEnv(GymWrapper):
    """A ``GymWrapper`` of a gymnasium ``SyncVectorEnv`` of ``N`` envs whose ``set_seed(s)``
    seeds env ``i`` with the ``i``-th seed of TorchRL's chain from ``s`` (``s``,
    its next seed, ...) and returns the seed after the last, as ``SerialEnv`` does
    (gymnasium alone would seed them ``s, s + 1, ...``, the next call's seeds overlapping)."""

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        seeds = self._seeds(seed, static_seed)
        self.reset(seed=None if seed is None else seeds[:-1])
        return seeds[-1]

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    def _seeds(self, seed: int | None, static_seed: bool) -> list:
        seeds = [seed]
        for _ in range(self.batch_size[0]):
            nxt = seeds[-1] if seed is None or static_seed else next_seed(seeds[-1])
            seeds.append(nxt)
        return seeds


def _gym_wrapper(env_id: str, num_envs: int) -> GymWrapper:
    """``GymWrapper`` of ``float32_observations(gymnasium.make(env_id))`` (``num_envs`` of them in
    a :class:`ChainSeededVectorEnv`), the simulator's problems turned into hints."""
    import gymnasium

    try:
        import gymnasium_robotics

        gymnasium.register_envs(gymnasium_robotics)
        if num_envs == 1:
            return GymWrapper(_float32_env(env_id))
        vector = gymnasium.vector.SyncVectorEnv(
            [functools.partial(_float32_env, env_id)] * num_envs,
            autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED,
        )
        return ChainSeededVectorEnv(vector)
    except gymnasium.error.DependencyNotInstalled as err:
        raise RuntimeError(f"{env_id} needs MuJoCo: {err}. {INSTALL_HINT}") from err
    except ModuleNotFoundError as err:
        if err.name != "mujoco":
            raise
        raise RuntimeError(
            f"{env_id} needs MuJoCo, which is not installed. {INSTALL_HINT}"
        ) from err
    except gymnasium.error.Error as err:
        raise UnknownEnvError(f"env_id={env_id!r}: {err}") from err
    except TypeError:  # float32_observations: not a goal task's Dict of Box observations
        raise
    except Exception as err:
        gl = os.environ.get("MUJOCO_GL")
        if gl is not None or "GL" in str(err):
            raise RuntimeError(
                f"{env_id}: {type(err).__name__}: {err}. {GL_HINT.format(gl=gl)}"
            ) from err
        raise


def _float32_env(env_id: str):
    import gymnasium

    return float32_observations(gymnasium.make(env_id, disable_env_checker=True))  # as GymEnv


def float32_observations(env):
    """``env`` (a gymnasium env with a ``Dict`` of float64 ``Box`` observations, as every
    gymnasium-robotics goal task) with each entry cast to float32, its space too."""
    import gymnasium
    from gymnasium import spaces

    space = env.observation_space
    if not isinstance(space, spaces.Dict) or not all(
        isinstance(box, spaces.Box) for box in space.spaces.values()
    ):
        raise TypeError(f"float32_observations: expected a Dict of Box spaces, got {space}.")
    float32 = spaces.Dict(
        {
            key: spaces.Box(
                box.low.astype(np.float32), box.high.astype(np.float32), box.shape, np.float32
            )
            for key, box in space.items()
        }
    )
    return gymnasium.wrappers.TransformObservation(env, _as_float32, float32)


def _as_float32(observation: dict) -> dict:
    return {key: value.astype(np.float32) for key, value in observation.items()}
