# nmpc_lbf_msgs/msg/BarrierWeights: the learned barrier network h_hat(x, y) of one robot.
# header.stamp is the stamp of the scan the weights were last trained on.
std_msgs/Header header
# layer sizes, input first: [2, 32, 32, 16, 16, 8, 1]
uint32[] layer_sizes
# for each layer in order: weight matrix (out x in, row-major, torch's nn.Linear layout), then bias
float32[] weights
# the network's input is (p - input_offset) * input_scale, p the global position in metres
float64[] input_offset
float64 input_scale
# tanh on every hidden layer; the output layer is linear
string activation
