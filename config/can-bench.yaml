# The biflex XY stage on two CiA 402 linear current amplifiers on a real CAN bus (SocketCAN).
# An example to adapt, not to run as it is: check every object index and scale against your
# drive's EDS and manual, and commission the axes (coil, stage) on your bench first.
#
#   sudo ip link set can0 up type can bitrate 1000000
#   vcmd check config/can-bench.yaml
#   vcmd run config/can-bench.yaml --scan circle:diameter=2mm,frequency=0.15Hz --duration 10
#
# Every key is in SI units and names its unit.

loop:
  # Bus load sets the rate: per cycle one SYNC (~50 bit), per drive an RPDO (~100 bit) and a
  # TPDO (~110 bit), about 490 bit for two drives - half of a 1 Mbit/s bus at 1 kHz. 2 kHz would
  # need the whole bus; 500 kbit/s allows 500 Hz.
  rate_hz: 1000
  clock: real                      # the default for can402 (auto); written out to be plain
  settle_s: 0.05
  realtime: {priority: 80, lock_memory: true}

devices:
  amps:
    driver: can402
    interface: socketcan           # any python-can interface: pcan, kvaser, vector, slcan, ...
    channel: can0
    bitrate: 1000000               # ignored by socketcan (set with `ip link`), used by others
    nodes: {x: 5, y: 6}            # vcmd channel -> CANopen node id (as set on the drives)
    host_node_id: 127              # the drives consume this heartbeat (0x1016); no other node may use it

    # Where your drive keeps coil current and output voltage, and the target current.
    # Output voltage is always manufacturer-specific; the standard current actual value (0x6078)
    # is in permille of rated current, far too coarse for micrometres, so most VCM drives offer
    # a finer object. Types: int16 or int32; statusword + current + voltage must fit 64 bits.
    current_actual: {index: 0x2100, subindex: 0, type: int16, scale_a_per_count: 7.62939453125e-05}
    voltage_actual: {index: 0x2101, subindex: 0, type: int16, scale_v_per_count: 0.0006103515625}
    target_current: {index: 0x2102, subindex: 0, type: int32, scale_a_per_count: 1.0e-06}
    mode_of_operation: -1          # 0x6060: your drive's (cyclic synchronous) current mode
    current_limit_a: 2.0           # written to 0x6073 in permille of 0x6075 and read back

    # The drive's own watchdogs, written at start-up and read back (a drive that does not keep
    # them is refused). They stop the coil when this loop stops: no SYNC, no host heartbeat.
    sync_timeout_index: 0x2110     # manufacturer-specific SYNC watchdog, UNSIGNED32 in us
    sync_timeout_s: 0.01           # 10 cycles
    drive_heartbeat_consumer_s: 0.05
    host_heartbeat_period_s: 0.01  # sent by the control loop, never by a timer

    # What the host expects of the drives.
    drive_heartbeat_period_s: 0.01 # written to 0x1017
    heartbeat_timeout_s: 0.05
    tpdo_timeout_s: 0.0006         # TPDOs are due this long after SYNC (2 drives: ~0.3 ms of bus)
    max_missed_tpdo: 1             # one late TPDO is held; the second in a row is a fault
    enable_timeout_s: 0.05
    boot_timeout_s: 2.0

    # The converters' noise, for tuning the estimator (from the drive's datasheet or measured
    # with the coil open: `vcmd estimate` on a recording at rest).
    voltage_noise_v: 0.0006
    current_noise_a: 0.000076

# The model vcmd controls with: replace with what commissioning measured on your bench.
axes:
  x:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: amps, channel: x}
    drive: {device: amps, channel: x}
    estimator: {kind: kalman, track_resistance: false}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
  y:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: amps, channel: y}
    drive: {device: amps, channel: y}
    estimator: {kind: kalman, track_resistance: false}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
