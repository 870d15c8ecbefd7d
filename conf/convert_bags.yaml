# Convert ROS 2 bags (sqlite3 or mcap) into a kuka_pouring zarr replay buffer.
#   python -m diffpour.real_world.convert_bags input=DIR_OR_BAGS output=DATASET.zarr
# One bag is one episode. Set an optional topic to null to leave its field out.
# Two lbr_fri_ros2_stack arms launched under the namespaces left and right:
#   python -m diffpour.real_world.convert_bags bag_layout=lbr_namespaced input=... output=...

defaults:
  - _self_
  - bag_layout: null  # conf/bag_layout/*.yaml: topic settings of a known setup
  - override hydra/job_logging: stdout  # log to the console, write no log file

input: ???            # a bag, a folder of bags, or a list of either
output: ???           # zarr dataset; created, or appended to when it exists

rate_hz: 10.0         # target clock of the dataset
image_size: [240, 320]  # [height, width] of the stored frames
max_gap_s: 0.1        # nearest sample must lie within this of every tick, else the bag is skipped

joint_states:         # sensor_msgs/JointState; effort = raw measured joint torque
  # A topic or a list of topics shared by the arms: every joint name below must appear in
  # exactly one of them (the arms' names must differ). Or one topic per arm,
  # {left: TOPIC, right: TOPIC}: the topic decides the arm, the names the order within it,
  # so both arms may use the same names (e.g. lbr_A1..lbr_A7 under two namespaces).
  topics: /lbr/joint_states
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

external_torque:      # optional -> data/external_torque; topics as in joint_states
  # sensor_msgs/JointState (effort, matched by the joint names above) or lbr_fri_idl/LBRState
  # (external_torque, one topic per arm: {left: /left/lbr/state, right: /right/lbr/state})
  topics: null

commanded:            # optional commanded joint positions for the action; topics as above
  # sensor_msgs/JointState (position, matched by the joint names above),
  # std_msgs/Float64MultiArray (one topic with 14 values left..right, or one per arm with 7)
  # or lbr_fri_idl/LBRState (commanded_joint_position, one topic per arm)
  topics: null

action_source: auto   # auto | commanded | next_measured (auto: commanded when recorded)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
