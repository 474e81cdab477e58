"""Scenario files: typed models, defaults and loading (one place for keys and errors)."""
