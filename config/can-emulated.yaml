# The biflex XY stage of config/sim-xy.yaml behind two emulated CiA 402 current amplifiers.
# They are nodes 5 and 6 on python-can's `virtual` bus. The can402 driver starts the emulated
# drives itself (`emulate: true`), so this runs anywhere python-can and canopen are installed:
#
#   vcmd run config/can-emulated.yaml --scan circle:diameter=2mm,frequency=0.15Hz --duration 10
#
# Every key is in SI units and names its unit.

loop:
  # 1 kHz: what a 1 Mbit/s bus carries for two drives (SYNC + 2 RPDO + 2 TPDO ~ 490 bit per cycle,
  # about half the bus) - the same rate as config/can-bench.yaml, so this config is what the
  # bench will do, not what a Python loop on a virtual bus could do.
  rate_hz: 1000
  # Virtual time, in lockstep: each emulated drive advances its plant one period per SYNC, so the
  # run is repeatable and faster than real time. The drives' watchdogs still run on the wall clock,
  # which a loop running faster than real time always satisfies.
  clock: virtual
  settle_s: 0.05

devices:
  amps:
    driver: can402
    interface: virtual
    channel: vcmd-can-emulated
    bitrate: 1000000
    nodes: {x: 5, y: 6}            # vcmd channel -> CANopen node id
    host_node_id: 127              # the id of the heartbeat the drives consume
    # the drives' objects (the defaults, written out): 16-bit converter codes and a uA target
    current_actual: {index: 0x2100, subindex: 0, type: int16, scale_a_per_count: 7.62939453125e-05}
    voltage_actual: {index: 0x2101, subindex: 0, type: int16, scale_v_per_count: 0.0006103515625}
    target_current: {index: 0x2102, subindex: 0, type: int32, scale_a_per_count: 1.0e-06}
    current_limit_a: 2.0
    # In lockstep the host waits for the drive, not for a deadline: a generous TPDO wait keeps a
    # busy machine from looking like a late drive. The watchdogs (wall clock) are much looser
    # than on the bench (config/can-bench.yaml) for the same reason: a CI machine may stall the
    # loop for 50 ms. While a drive is silent each tick waits tpdo_timeout_s for its TPDO, so the
    # other drives see a SYNC only every 0.1 s: their SYNC watchdog must stay well above that, or
    # it fires first and hides which drive went quiet.
    tpdo_timeout_s: 0.1
    sync_timeout_s: 0.3
    drive_heartbeat_consumer_s: 0.2
    heartbeat_timeout_s: 0.2
    emulate: true
    emulation:                     # the true plant behind the drives, as in config/sim-xy.yaml
      stage: biflex-xy
      seed: 1
      amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}
      converters:
        voltage_noise_v: 0.0006
        current_noise_a: 0.000076
        voltage_offset_v: 0.002
        current_offset_a: 0.00005

# The model vcmd controls with: what commissioning measured (here, the paper's figures).
# The PID gains are config/sim-xy.yaml's (tuned at 10 kHz). At 1 kHz with the bus's one period of
# transport delay the loop keeps 41 deg of phase margin and 11.5 dB of gain margin
# (tests/test_can402_margins.py) and tracks the 2 mm circle to about 1 um RMS.
# The estimator tracks the coil resistance as at 10 kHz (its model-error term keeps it steady at
# 1 kHz too: 0.29 / 0.27 um RMS on the 10 s circle).
# The amplifier's response is modelled (the emulated drives' current loop: 2 kHz, critically
# damped, what `vcmd identify electrical` fits). A drive acts on a target a SYNC late, which
# the model allows for (can402's command_delay_ticks); with the model the force-step detector
# holds at 1 kHz and is on (docs/estimator.md, "Where the force-step detector is on").
axes:
  x:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: amps, channel: x}
    drive: {device: amps, channel: x}
    amplifier: {bandwidth_hz: 2000.0, damping_ratio: 1.0, supply_v: 24.0}
    estimator: {kind: kalman}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
  y:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: amps, channel: y}
    drive: {device: amps, channel: y}
    amplifier: {bandwidth_hz: 2000.0, damping_ratio: 1.0, supply_v: 24.0}
    estimator: {kind: kalman}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}

scan: circle:diameter=2mm,frequency=0.15Hz
