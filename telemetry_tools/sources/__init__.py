"""Where telemetry comes from: simulated atmospheres, bench emulators, array files, AOT FITS."""
