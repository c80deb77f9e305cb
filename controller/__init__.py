"""Crane kinematics, the APF / null-space control law, and the 10 ms control loop."""
