"""A quiet start for the recipe's scripts (the library itself prints nothing). Import it first.

- gymnasium-robotics 1.4.2 prints, when imported, a notice that Adroit rewards changed in
  1.2.1 (no env of this project); it comes from ``farama_notifications``' table.
- TorchRL logs an INFO line per storage it initialises; its level is read from
  ``RL_LOGGING_LEVEL`` when torchrl is imported (set it to INFO to see them again). The
  collector worker processes inherit the variable.
"""

import os

import farama_notifications

farama_notifications.notifications.pop("gymnasium_robotics", None)
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
