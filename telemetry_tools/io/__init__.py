"""Array files and ESO AOT FITS: readers and writers at the edge (no MCAP)."""
