"""Controller design from plant models and specifications: pure functions, no I/O."""
