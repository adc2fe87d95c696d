# The paper's biflex XY flexure stage (section 4) on the built-in simulator.
# This is vcmd's default config:  vcmd run config/sim-xy.yaml --scan circle:diameter=2mm,frequency=0.15Hz
#
# Every key is in SI units and names its unit. `vcmd check config/sim-xy.yaml` prints this file
# resolved, with every default filled in.

loop:
  rate_hz: 10000            # the control loop's fixed rate
  settle_s: 0.05            # held disabled at start while the converters' offsets are averaged

devices:
  plant:
    driver: sim
    stage: biflex-xy        # the true plant: the paper's section 4 values on channels x and y
    seed: 1                 # noise is seeded: the same run twice gives the same recording
    amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}
    adc:                    # 16-bit converters with about 1 LSB of noise
      bits: 16
      voltage_range_v: 25.0    # covers the amplifier supply: a clipped reading is a fault
      current_range_a: 2.5
      voltage_noise_v: 0.0006
      current_noise_a: 0.000076
      voltage_offset_v: 0.002
      current_offset_a: 0.00005
    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}

# The model vcmd controls with: what commissioning measured (here, the paper's figures).
axes:
  x:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: plant, channel: x}
    drive: {device: plant, channel: x}
    amplifier: {bandwidth_hz: 2000.0, damping_ratio: 1.0, supply_v: 24.0}   # response: vcmd identify electrical; supply: its rating
    estimator: {kind: kalman}          # or: backemf (the paper's eq. 3)
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
  y:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: plant, channel: y}
    drive: {device: plant, channel: y}
    amplifier: {bandwidth_hz: 2000.0, damping_ratio: 1.0, supply_v: 24.0}
    estimator: {kind: kalman}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}

scan: circle:diameter=2mm,frequency=0.15Hz
