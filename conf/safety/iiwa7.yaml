# Safety filter of the commanded targets of the two iiwa 7 arms
# (diffpour/safety/action_safety.py; these are its defaults). The robot side
# (diffpour.real_world.serving.safe_client.SafePolicyClient) filters every target with them; the
# simulated rollouts take the same node as task.env_runner.safety (off there by default).
enabled: true                   # false: no limits; a NaN or Inf target still holds position
mode: clamp                     # clamp: send the nearest target that passes; stop: hold the
                                # last safe target for the rest of the chunk
control_hz: 10.0                # the robot's control rate: the step limits are per period
joint_margin_rad: 0.01          # stay this far inside the joint ranges of sim/assets/iiwa7.xml
max_joint_speed_fraction: 0.8   # of the data-sheet joint speeds (JOINT_SPEED_LIMITS); the
                                # scripted expert moves at up to 0.5
max_gripper_rate: 2.0           # command units (0 open..1 closed) per second; the expert: 1.67
# Optional TCP box per arm, [m] in that arm's base frame, e.g. (the expert stays inside):
#   {left: {min: [0.3, -0.7, 0.0], max: [0.9, 0.1, 0.7]},
#    right: {min: [0.3, -0.1, 0.0], max: [0.9, 0.7, 0.7]}}
workspace: null
