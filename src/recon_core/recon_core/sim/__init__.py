"""Simulation lab: procedural ground-truth scenes, proxies, rendering and textures."""
