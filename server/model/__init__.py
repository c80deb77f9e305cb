"""The robot model: kinematics, link meshes and the paper scenario's geometry (below server and controller)."""
