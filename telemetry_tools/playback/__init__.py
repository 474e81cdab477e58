"""Replay of recorded telemetry: what a replay reads, the one train/eval split, the engine."""
