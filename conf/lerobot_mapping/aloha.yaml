# LeRobot feature -> diffpour key, for a two-arm ALOHA recording (lerobot/aloha_static_*,
# aloha_sim_*): state, action and effort of both arms (6 joints + gripper each, 14 values,
# where kuka_pouring has 7 joints per arm and the grippers last) and four cameras, of which
# the top and the wrist cameras take diffpour's camera names.
#   python -m diffpour.dataset.lerobot_import DIR out=STORE mapping=aloha
# Add or rename with map.<feature>=<key> (map.observation.images.cam_low=camera_3), leave one
# out with map.<feature>= ; a feature named here that the dataset lacks stops the import.
observation.images.cam_high: camera_0         # top view
observation.images.cam_left_wrist: camera_1
observation.images.cam_right_wrist: camera_2
observation.state: robot_state
observation.effort: joint_torque              # measured joint torque (effort)
action: action
