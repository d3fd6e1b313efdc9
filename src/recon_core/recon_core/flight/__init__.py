"""From viewpoints to a flown mission: mission items, exports (QGC, KML, COLMAP), the MAVLink
client, and the simulated vehicle used by tests and the demo."""
