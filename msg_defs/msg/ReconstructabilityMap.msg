# Per-point reconstructability predicted for a set of viewpoints.
std_msgs/Header header
# N*3 row-major positions (metres).
float32[] points
# N values, one per point; larger is better. Scale depends on the predictor.
float32[] values
# Registry name of the predictor that produced the values.
string predictor
