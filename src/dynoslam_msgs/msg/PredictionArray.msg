# header.stamp: time of the state the forecasts start from; frame map.
std_msgs/Header header
string model                  # e.g. cvm, mlp, gat, gat_stochastic
PedestrianPrediction[] predictions
