# Serve a checkpoint's policy to a robot over TCP:
#   DIFFPOUR_POLICY_SECRET=... python -m diffpour.real_world.serve_policy checkpoint=PATH \
#       host=0.0.0.0 [port=5555]
# The robot side uses diffpour.real_world.serving.policy_client.PolicyClient (same secret), or
# diffpour.real_world.serving.safe_client.SafePolicyClient with the action filter and watchdog.
# Every key is checked by diffpour.real_world.serving.config: checkpoint, device, use_ema and
# secret_file by ServePolicyConfig, the others by ServerConfig (the server's settings, with
# these defaults). An unknown key or a wrong value stops the server with one line naming it.
checkpoint: ???
host: 127.0.0.1            # loopback only; the workstation's address serves a robot network
port: 5555                 # 0: an ephemeral port (printed at start)
device: auto               # cuda when available, else cpu
use_ema: true              # the EMA weights (false: the raw training weights)
num_inference_steps: null  # null: the checkpoint's policy.num_inference_steps
seed: null                 # an integer makes each session's samples reproducible
control_hz: null           # null: the checkpoint's task control rate, else 10 Hz

# Access. Any host but loopback needs a shared secret (at least 16 bytes; the robot side
# gives the same one to PolicyClient(secret=...)), or insecure=true on a network you trust.
# Pass it in the environment or a file: a value on the command line is recorded in the run
# directory's .hydra/overrides.yaml.
secret: ${oc.env:DIFFPOUR_POLICY_SECRET,null}
secret_file: null          # a file holding the secret (instead of the environment variable)
insecure: false            # true: serve a non-loopback host without a secret
auth_timeout_s: 5.0        # a connection that has not authenticated by then is closed
obs_range_margin: 1.0      # act replies count low-dim values beyond the training range by more
                           # than this (normalized units): the robot side's watchdog; null: off

# Deadlines (each missed one closes the connection with an error naming it).
handshake_timeout_s: 5.0   # a connection's first whole frame must arrive this soon
frame_timeout_s: 30.0      # a frame that stalls this long part-way is dropped (connection closed)
idle_timeout_s: 60.0       # a connection silent this long is closed, its session kept; null: never

max_frame_bytes: 67108864  # larger frames are refused (and the connection closed)
max_header_bytes: 1048576  # larger JSON headers are refused likewise
session_ttl_s: 300.0       # a disconnected session's history is kept this long for a reconnect
max_sessions: 64
max_connections: 16

hydra:
  run:
    dir: outputs/serve/${now:%Y.%m.%d}/${now:%H.%M.%S}   # the server log
