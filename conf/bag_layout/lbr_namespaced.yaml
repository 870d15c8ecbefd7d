# @package _global_
# Two lbr_fri_ros2_stack arms launched under the namespaces left and right: each publishes
# <ns>/lbr/joint_states with the joint names lbr_A1..lbr_A7 and its state (external torque,
# commanded position) as lbr_fri_idl/LBRState on <ns>/lbr/state. Cameras and grippers keep
# the settings of convert_bags.yaml; override them on the command line.
#   python -m diffpour.real_world.convert_bags bag_layout=lbr_namespaced input=... output=...
joint_states:
  topics: {left: /left/lbr/joint_states, right: /right/lbr/joint_states}
  left_joint_names: [lbr_A1, lbr_A2, lbr_A3, lbr_A4, lbr_A5, lbr_A6, lbr_A7]
  right_joint_names: [lbr_A1, lbr_A2, lbr_A3, lbr_A4, lbr_A5, lbr_A6, lbr_A7]

external_torque:
  topics: {left: /left/lbr/state, right: /right/lbr/state}

commanded:
  topics: {left: /left/lbr/state, right: /right/lbr/state}
