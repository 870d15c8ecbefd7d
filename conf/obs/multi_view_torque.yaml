# Observation variant: all three cameras, joint state and raw joint torque.
name: multi_view_torque
keys: [camera_0, camera_1, camera_2, robot_state, joint_torque]
torque_representation: raw   # raw | residual (tau - tau_grav(q)); used when keys include joint_torque
