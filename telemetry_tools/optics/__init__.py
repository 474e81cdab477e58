"""Optics of the residuals: focal-plane images (PSF, Strehl, coronagraph) and temporal spectra."""
