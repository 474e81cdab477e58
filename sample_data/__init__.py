"""Scenario files shipped with telemetry_tools (load with importlib.resources)."""
