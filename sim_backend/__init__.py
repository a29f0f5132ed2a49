"""The simulated workstation: world, devices, the simulated farmer, and the judge.

cvfd's pipeline layers never import this package; the HAL factory and the simulation
and benchmark entry points may. So far it holds the simulated farmer
(:mod:`sim_backend.farmer`), who guides the (kinematic) arm through a task.
"""
