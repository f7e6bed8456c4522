"""A quiet start for the recipe's scripts (the library itself prints nothing), and OpenMP's
wait policy. Import it first, before torch.

- gymnasium-robotics 1.4.2 prints, when imported, a notice that Adroit rewards changed in
  1.2.1 (no env of this project); it comes from ``farama_notifications``' table.
- TorchRL logs an INFO line per storage it initialises; its level is read from
  ``RL_LOGGING_LEVEL`` when torchrl is imported (set it to INFO to see them again). The
  collector worker processes inherit the variable.
- OpenMP threads that wait for work sleep at once (``OMP_WAIT_POLICY=PASSIVE``) instead of
  spinning: with one of 2 cores taken by another process, spinning made a FetchPush run 1.8x
  slower than ``threads=1`` (``benchmarks/threads_under_load.py``, docs/benchmarks.md). It is
  read when torch loads its OpenMP runtime (workers inherit it); an ``OMP_WAIT_POLICY`` or
  ``GOMP_SPINCOUNT`` of the environment is kept.
"""

import os

import farama_notifications

farama_notifications.notifications.pop("gymnasium_robotics", None)
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
