"""handtrack-live: the live Foxglove WebSocket view of a running rig (services/live/server.py)."""
