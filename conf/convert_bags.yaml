# Convert ROS 2 bags (sqlite3 or mcap) into a kuka_pouring zarr replay buffer.
#   python -m diffpour.real_world.convert_bags input=DIR_OR_BAGS output=DATASET.zarr
# One bag is one episode. Set an optional topic to null to leave its field out.

defaults:
  - override hydra/job_logging: stdout  # log to the console, write no log file
  - _self_

input: ???            # a bag, a folder of bags, or a list of either
output: ???           # zarr dataset; created, or appended to when it exists

rate_hz: 10.0         # target clock of the dataset
image_size: [240, 320]  # [height, width] of the stored frames
max_gap_s: 0.1        # nearest sample must lie within this of every tick, else the bag is skipped

joint_states:
  # One combined topic (as lbr_fri_ros2_stack publishes) or one topic per arm; every joint
  # name below must appear in exactly one of them. effort = raw measured joint torque.
  topics: [/lbr/joint_states]
  left_joint_names: [left_A1, left_A2, left_A3, left_A4, left_A5, left_A6, left_A7]
  right_joint_names: [right_A1, right_A2, right_A3, right_A4, right_A5, right_A6, right_A7]

cameras:              # sensor_msgs/Image (rgb8, bgr8, mono8) or sensor_msgs/CompressedImage
  camera_0: /camera_top/color/image_raw            # fixed top view
  camera_1: /camera_left/color/image_raw           # left wrist
  camera_2: /camera_right/color/image_raw          # right wrist

grippers:             # std_msgs/Float64 (data) or sensor_msgs/JointState (position)
  left:
    topic: /left_gripper/command
    joint_name: null  # JointState only: which joint; null = the first position
  right:
    topic: /right_gripper/command
    joint_name: null
  open_value: 0.0     # recorded value of an open gripper  -> 0
  closed_value: 1.0   # recorded value of a closed gripper -> 1
  hold: false         # true: latest command at or before each tick, without a gap limit

wrench:               # optional geometry_msgs/WrenchStamped per arm -> data/ee_wrench
  left: null
  right: null

external_torque:      # optional sensor_msgs/JointState topics (effort) -> data/external_torque
  topics: []

commanded:            # optional commanded joint positions for the action
  # sensor_msgs/JointState (matched by the joint names above) or std_msgs/Float64MultiArray
  # (one topic with 14 values left..right, or one topic per arm with 7 values each)
  topics: []

action_source: auto   # auto | commanded | next_measured (auto: commanded when recorded)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
