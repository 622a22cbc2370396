"""Offline tools: simulate, compare, sweeps, run analysis, summaries, plots, design."""
