"""Optical models: pupil, atmosphere, deformable mirror, wavefront sensor, focal plane (PSF,
Strehl, coronagraph) and temporal spectra; pure numpy/scipy.
"""
