"""Geometry at the bottom of the core: meshes and CityJSON, frames, cameras, surface sampling,
visibility by ray casting. Imports nothing else from recon_core."""
