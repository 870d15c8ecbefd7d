# Observation variant: fixed top camera and joint state.
name: single_view
keys: [camera_0, robot_state]
