"""The ROS 2 message types the bag tools know: ROS 2 Humble's plus the lbr_fri_ros2_stack's state.

Bags that embed their message definitions (mcap, and sqlite3 from ROS 2 Iron on) are read
with those. Humble's sqlite3 recorder embeds none, so a type outside ROS 2 Humble, like the
lbr stack's ``lbr_fri_idl/msg/LBRState``, must be known here to be read.
"""

from functools import lru_cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

LBR_STATE = "lbr_fri_idl/msg/LBRState"

# The state an lbr_fri_ros2_stack arm publishes on <namespace>/lbr/state, field by field as
# the stack's lbr_fri_idl package defines it. It has no header: its time_stamp_* fields are
# the KUKA controller's clock, not ROS time.
LBR_STATE_DEFINITION = """
float64 sample_time
int8 session_state
int8 connection_quality
int8 safety_state
int8 operation_mode
int8 drive_state
int8 client_command_mode
int8 overlay_type
int8 control_mode
uint32 time_stamp_sec
uint32 time_stamp_nano_sec
float64[7] measured_joint_position
float64[7] commanded_joint_position
float64[7] measured_torque
float64[7] commanded_torque
float64[7] external_torque
float64[7] ipo_joint_position
float64 tracking_performance
"""

# Its per-joint fields (7 values each, joints A1..A7 of one arm).
LBR_STATE_JOINT_FIELDS = (
    "measured_joint_position",
    "commanded_joint_position",
    "measured_torque",
    "external_torque",
)


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """ROS 2 Humble's types plus LBRState (built once; treat as read-only)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(LBR_STATE_DEFINITION, LBR_STATE))
    return store
