"""Plant models: the PlantModel shape of services/algorithms/shapes.py."""
