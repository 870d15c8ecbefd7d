# low_dim plus each hand's pose (ee_pose: forward kinematics of the measured joints, in the
# arm's base frame): where the hand is, beside where the containers are, so the policy need
# not learn the arm's kinematics from the demonstrations to put a hand on a container.
name: low_dim_ee
keys: [robot_state, joint_torque, object_state, ee_pose]
torque_representation: raw
