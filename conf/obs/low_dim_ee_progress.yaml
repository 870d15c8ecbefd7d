# low_dim_ee plus pour_progress: each arm's held mass [kg] and the poured fraction, estimated
# from the joint torques step by step (diffpour.force.progress), as in
# multi_view_torque_progress. Without it nothing the low-dim policy observes says whether the
# pour has happened: the right arm holding the target up and the left holding the source
# above it look alike before and after the pour.
name: low_dim_ee_progress
keys: [robot_state, joint_torque, object_state, ee_pose, pour_progress]
torque_representation: raw
# ProgressConfig settings (conf/segment.yaml's progress block); null: its defaults, with the
# torque recording and container masses the store records.
progress: null
