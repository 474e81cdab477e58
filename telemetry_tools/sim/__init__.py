"""Simulators as explicit stepping objects: frozen flow and the closed-loop bench."""
