# Observation variant: top and both wrist cameras and joint state.
name: multi_view
keys: [camera_0, camera_1, camera_2, robot_state]
torque_representation: raw   # raw | residual (tau - tau_grav(q)); used when keys include joint_torque
