# Serve a checkpoint's policy to a robot over TCP:
#   python -m diffpour.real_world.serve_policy checkpoint=PATH [host=0.0.0.0] [port=5555]
# The robot side uses diffpour.real_world.policy_client.PolicyClient.
checkpoint: ???
host: 127.0.0.1            # loopback only; use the workstation's address to serve a robot network
port: 5555                 # 0: an ephemeral port (printed at start)
device: auto               # cuda when available, else cpu
use_ema: true              # the EMA weights (false: the raw training weights)
num_inference_steps: null  # null: the checkpoint's policy.num_inference_steps
seed: null                 # an integer makes each session's samples reproducible
control_hz: null           # null: the checkpoint's task control rate, else 10 Hz

max_frame_bytes: 67108864  # larger frames are refused (and the connection closed)
frame_timeout_s: 30.0      # a frame that stalls this long part-way is dropped (connection closed)
session_ttl_s: 300.0       # a disconnected session's history is kept this long for a reconnect
max_sessions: 64
max_connections: 16

hydra:
  run:
    dir: outputs/serve/${now:%Y.%m.%d}/${now:%H.%M.%S}   # the server log
