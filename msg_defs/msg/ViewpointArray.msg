# A set of camera viewpoints in the `map` frame (local ENU metres).
# Orientation is the camera optical frame (x right, y down, z forward, REP 103).
std_msgs/Header header

# N*3 row-major positions (x, y, z) in metres.
float32[] positions
# N*4 row-major quaternions (x, y, z, w), optical frame -> map.
float32[] orientations

CameraModel camera
