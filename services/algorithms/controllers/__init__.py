"""Controllers: the Controller shape of services/algorithms/shapes.py."""
