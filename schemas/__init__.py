"""Message schemas of the telemetry log (the source of truth, shipped in the wheel)."""
