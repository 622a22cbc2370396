"""The live view: a Foxglove WebSocket server that bridges a running loop's Zenoh keys
(``adaptlab foxglove``, ``up --foxglove``; docs/foxglove.md)."""
