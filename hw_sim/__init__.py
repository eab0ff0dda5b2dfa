"""hw_sim: a simulated utility vehicle, its world and its sensors, on natnav's real wire protocols."""
