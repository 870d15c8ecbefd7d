# Observation variant: fixed top camera and joint state.
name: single_view
keys: [camera_0, robot_state]
torque_representation: raw   # raw | residual (tau - tau_grav(q)); used when keys include joint_torque
