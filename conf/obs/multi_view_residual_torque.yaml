# Observation variant: the force-integrated multi-view keys with gravity-compensated torque
# (tau_raw - tau_grav(q) from the project's iiwa 7 model), the thesis's open question:
#   python train.py -m obs=multi_view_torque,multi_view_residual_torque
name: multi_view_residual_torque
keys: [camera_0, camera_1, camera_2, robot_state, joint_torque]
torque_representation: residual
