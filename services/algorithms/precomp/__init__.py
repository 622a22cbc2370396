"""The adaptive static-gain precompensator (thesis ch. IV) and its join/leave transitions."""
