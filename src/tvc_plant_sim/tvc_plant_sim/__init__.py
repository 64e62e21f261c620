"""The simulated rig: parameters, the linear model, nonlinear elements, the simulator, and
the ROS node that publishes its sensors."""
