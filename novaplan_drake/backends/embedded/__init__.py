"""Embedded backends: CPU-only, weight-free, deterministic with a seed.

They let the whole method run without foundation models (shared/DESIGN.md
section 5). Only the twin video generator may read the simulator's scene
snapshot, and only to imagine; the perception backends read the video's
pixels and its declared hidden channels (see `hidden`).
"""
