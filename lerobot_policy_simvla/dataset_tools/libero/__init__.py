"""Offline LIBERO tooling: asset set-up (`offline`), a scripted expert (`expert`), a demo recorder (`record`).

Nothing is imported here so that `python -m lerobot_policy_simvla.dataset_tools.libero.<module>` runs
cleanly and importing the policy never pulls in the simulator.
"""
