"""Pure algorithms: controllers, plants, references, precompensators, emulated chips; no I/O."""
