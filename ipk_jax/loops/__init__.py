"""Who steps an env: the jitted simulator epoch (sim.py), the host-side acting step (host.py) and the epoch loop around both (epochs.py)."""
