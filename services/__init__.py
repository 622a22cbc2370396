"""adaptlab: a distributed adaptive-control laboratory over Eclipse Zenoh."""

__version__ = "0.2.0"  # pyproject reads it (dynamic version); `adaptlab --version` prints it
