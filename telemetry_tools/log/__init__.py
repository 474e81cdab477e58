"""The MCAP telemetry log: schemas, streaming writer, seeking reader, recovery of damaged files."""
