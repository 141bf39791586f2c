"""The web viewer: ``core.Viewer`` owns the state and the panels (map, debug, inspect, live)."""
