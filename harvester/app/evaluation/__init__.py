"""Evaluation on the simulated robot (application layer: may use ``sim_drivers``)."""
