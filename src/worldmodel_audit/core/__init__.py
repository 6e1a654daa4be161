"""The shared helpers: the bottom layer, which every stage may import and which imports no stage.

Errors, defaults, file output (atomic writes, output locks, cache seals), provenance, progress, torch
threads, the one plug-in loader, JSON Schema checks, and running a model's code (`usercode`).
"""
