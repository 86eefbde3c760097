"""Simulated optical bench shared by the simulated camera and actuator drivers.

``bench`` (OpticalBench, BenchSpec), ``aberrations`` (phase screens), ``apodisers``
(pupil amplitude), ``correctors`` (SLM, DM), ``detectors`` (Hawaii-I, CoolSnap).
"""
