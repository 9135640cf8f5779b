# trr-edge configuration (/etc/trr-edge/config.yaml). Every key is optional; the values
# shown are the defaults unless noted. Documented in docs/config.md. Check a change with
#   trr-edge check --config /etc/trr-edge/config.yaml

# The bundle to run: a directory written by 'trr-export bundle' (default: none, pass --bundle).
bundle: /var/lib/trr-edge/current

# Where EMG comes from: synthetic (default, no hardware), mindrove (the Wi-Fi armband),
# playback:FILE.csv (the SDK's playback board), replay:REC.fif (paced replay).
source: mindrove

# Where angles go: none (default), stdout (JSON lines), serial:/dev/trr-hand,115200
# (framed serial v1), leap:/dev/serial/by-id/usb-FTDI_...-if00-port0 (LEAP Hand).
hand: none

# Predictions per second: 10, 20 or 50 (the model always sees the last 10 windows 100 ms apart).
rate_hz: 10

# Append one JSON line per prediction (angles and per-stage times) to this file.
telemetry: null

# The bundle's int8 model (true) or its float one (false); null: int8 where the bundle records
# it within one servo step of the float model on this platform (trr-edge check says which).
int8: null

log_level: info

mindrove:
  ip_address: null        # the SDK's default
  ip_port: null
  timeout_s: 3.0          # connection timeout per attempt
  buffer_samples: 5000    # SDK ring buffer (10 s at 500 Hz; the SDK default reserves 257 MB)
  package_modulo: 256     # the package-number counter wraps here
  poll_ms: 5.0            # period of the polls of the SDK's buffer (latency + <= 5 ms)

stream:
  stall_ms: 200           # no samples for this long: safe pose, then reconnect
  saturation_uv: 100000   # |sample| at or above this is treated as saturated
  settle_samples: 100     # after a bad sample, windows are skipped for this many more
  reconnect_min_s: 0.5    # back-off between reconnect attempts, doubling up to the max
  reconnect_max_s: 5.0

guard:
  smoothing: none         # none or one_euro
  min_cutoff: 1.0         # One-Euro parameters
  beta: 0.4
  d_cutoff: 1.0
  max_speed_dps: 360      # maximum angular speed of any joint (deg/s); null: no limit
  safe_after_ms: 250      # no prediction for this long: safe pose
  safe_pose: null         # 15 angles in degrees; default: open hand (180°, within limits)

serial:
  baud: 115200
  heartbeat_ms: 100
  reopen_s: 0.5

leap:
  baud: 4000000
  torque_off_on_exit: true
  mapping: null           # per-joint overrides of the default human-to-LEAP mapping

monitor:
  summary_every_s: 10     # summary line to the journal and to systemd STATUS=
  sample_every_s: 1       # CPU temperature, frequency, throttling
  sysfs_root: /

synthetic:
  seed: 0
  subject: 1
  chunk_ms: 20

replay:
  realtime: true
  chunk: 25

# labels while in use, kept for the learner (docs/learning.md); null: none
labels:
  source: null            # camera:0 (trr-export label-video) or lsl:NAME (15 angles)
  mirror: false           # the camera sees the other hand
  arm: right              # the armband's side: right or left
  delay_ms: null          # null: estimated on the running buffer
  max_gap_ms: 150

learn:
  keep_dir: /var/lib/trr-edge/keep
  keep_minutes: 30        # the ring keeps the newest 30 minutes of windows
  min_free_mb: 200        # below this much free space nothing more is kept
  segment_s: 30
