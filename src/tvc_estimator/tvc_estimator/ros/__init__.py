"""The estimator package's ROS 2 side: recorder, replay and estimator nodes, the lockstep
runner that starts plant, controller and recorder as processes, and live campaigns."""
