"""Energy-Based Prioritization of hindsight experience (Zhao & Tresp, CoRL 2018) for TorchRL."""

# first: it checks MuJoCo before torchrl imports it (an install or GL problem gets a hint)
from torchrl_ebp.envs import make_goal_env

# isort: split
from torchrl_ebp.energy import quaternion_to_euler, trajectory_energy, transition_energy
from torchrl_ebp.per import HERPrioritizedSampler, HindsightPERSampler
from torchrl_ebp.presets import energy_preset
from torchrl_ebp.sampler import EnergyPrioritizedSampler
from torchrl_ebp.storage import IndexSelectStorage
from torchrl_ebp.transforms import TrajectoryEnergy

__version__ = "0.1.0"

__all__ = [
    "EnergyPrioritizedSampler",
    "HERPrioritizedSampler",
    "HindsightPERSampler",
    "IndexSelectStorage",
    "TrajectoryEnergy",
    "energy_preset",
    "make_goal_env",
    "quaternion_to_euler",
    "trajectory_energy",
    "transition_energy",
]
