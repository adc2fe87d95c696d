# One axis: the paper's single-axis double-parallelogram flexure (DPF), Table 1, on the simulator.
#   vcmd run config/sim-dpf.yaml --scan sine:axis=x,amplitude=2.5mm,frequency=1Hz
#
# Note: Table 1's damping (0.0345 N s/mm) makes this stage heavily overdamped (zeta ~ 6.4);
# it is kept as the paper gives it. See docs/estimator.md.

loop:
  rate_hz: 10000
  settle_s: 0.05

devices:
  plant:
    driver: sim
    stage: dpf
    seed: 1
    amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}
    adc: {bits: 16, voltage_range_v: 25.0, current_range_a: 2.5,
          voltage_noise_v: 0.0006, current_noise_a: 0.000076,
          voltage_offset_v: 0.002, current_offset_a: 0.00005}

axes:
  x:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 630.0, damping_n_s_per_m: 34.5, mass_kg: 0.0117}
    sense: {device: plant, channel: x}
    drive: {device: plant, channel: x}
    amplifier: {bandwidth_hz: 2000.0, damping_ratio: 1.0, supply_v: 24.0}   # response: vcmd identify electrical; supply: its rating
    estimator: {kind: kalman}
    pid: {kp: 200.0, ki: 20000.0, kd: 0.0}
    limits: {current_a: 2.0, position_m: [-0.0075, 0.0075], following_error_m: 0.0005}

scan: sine:axis=x,amplitude=2.5mm,frequency=1Hz
