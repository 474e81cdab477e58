"""Source to log: scenario, bench, AOT and array files into MCAP telemetry logs."""
