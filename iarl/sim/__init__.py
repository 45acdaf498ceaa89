"""Simulation: scenes, the PyBullet world, drone dynamics, sensors and the Gymnasium env.

Importing the package registers `iarl/Navigation-v0` with Gymnasium (`iarl.sim.gym_registration`); that stores
a name only, so PyBullet is imported when an env is made, not here.
"""

from iarl.sim.gym_registration import ENV_ID, register

register()

__all__ = ["ENV_ID", "register"]
