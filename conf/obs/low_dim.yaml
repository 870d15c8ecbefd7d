# Observation variant without cameras: joint state, raw torque and the containers' poses,
# which only the simulator knows. A check of the diffusion machinery itself, free of vision.
name: low_dim
keys: [robot_state, joint_torque, object_state]
torque_representation: raw
