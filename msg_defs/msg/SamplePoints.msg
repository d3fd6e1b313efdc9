# Sample points on the proxy surface, in the `map` frame.
std_msgs/Header header
# N*3 row-major positions (metres).
float32[] positions
# N*3 row-major unit outward normals.
float32[] normals
