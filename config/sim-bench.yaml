# A bench a month after commissioning (issue 14): the paper's biflex XY stage as a real one is.
#   vcmd run config/sim-bench.yaml --scan circle:diameter=2mm,frequency=0.15Hz --duration 20
#
# The simulator's TRUE plant (devices.plant) differs from the paper's values in every way a bench
# does; the axes' model below is not written by hand but is what vcmd's own commissioning measured
# on this bench (docs/commissioning.md, "A whole bench"):  python benchmarks/commission_bench.py
# --write. Commissioning saw the bench as it was then: without the payload mounted since. What
# it cannot see at all: the coil warming as it works (and the magnet behind it), the floor's and
# the cables' vibration. A cable's pull or drag is an event, not the bench's steady state: the
# benchmark's pull and drag cases add them. `python benchmarks/bench_realistic.py --config
# config/sim-bench.yaml` runs issue 14's cases on it.

loop:
  rate_hz: 10000
  settle_s: 0.05

devices:
  plant:
    driver: sim
    stage: biflex-xy          # the paper's values; each channel's true plant overrides them
    seed: 3
    amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}
    adc:
      bits: 16
      voltage_range_v: 25.0
      current_range_a: 2.5
      voltage_noise_v: 0.0006
      current_noise_a: 0.000076
      voltage_offset_v: 0.002
      current_offset_a: 0.00005
    vibration: {force_rms_n: 0.001, bandwidth_hz: 20.0}     # the floor: twice sim-xy's
    heating:                  # the coil on its mount: 8 K per watt, a minute's time constant
      thermal_resistance_k_per_w: 8.0
      thermal_time_constant_s: 60.0
      magnet_temperature_coefficient_per_k: -0.0012         # NdFeB: alpha falls 0.12 %/K
      magnet_time_constant_s: 600.0
      magnet_coupling: 0.5
    channels:
      x:
        coil: {resistance_ohm: 9.23, inductance_h: 0.00431, force_constant_n_per_a: 8.69}
        stage: {stiffness_n_per_m: 3742.0, damping_n_s_per_m: 4.4, mass_kg: 6.335}
        nonlinear: {reference_excursion_m: 0.001, force_constant_coefficients: [-0.004, -0.015],
                    stiffness_coefficients: [0.0, 0.008]}   # alpha 1.9 % down at +1 mm, k 0.8 % up
        eddy: {inductance_h: 0.001, resistance_ohm: 40.0}   # the pole piece's eddy currents
        parasitic: {mass_kg: 0.3, frequency_hz: 450.0, damping_ratio: 0.03}   # the coil on its bracket
      y:
        coil: {resistance_ohm: 8.98, inductance_h: 0.00418, force_constant_n_per_a: 8.92}
        stage: {stiffness_n_per_m: 3651.0, damping_n_s_per_m: 3.6, mass_kg: 6.335}
        nonlinear: {reference_excursion_m: 0.001, force_constant_coefficients: [0.003, -0.012],
                    stiffness_coefficients: [0.002, 0.006]}
        eddy: {inductance_h: 0.0008, resistance_ohm: 45.0}
        parasitic: {mass_kg: 0.25, frequency_hz: 380.0, damping_ratio: 0.03}
    payload:                  # mounted since commissioning: 4 % more moving mass
      - {channel: x, at_s: 0.0, mass_kg: 0.25}
      - {channel: y, at_s: 0.0, mass_kg: 0.25}
    disturbances:
      - {kind: noise, channel: x, force_rms_n: 0.001, bandwidth_hz: 50.0}   # the cables' own shake
      - {kind: noise, channel: y, force_rms_n: 0.001, bandwidth_hz: 50.0}

# >>> commissioned: benchmarks/commission_bench.py writes from here
axes:
  x:
    coil: {resistance_ohm: 9.254519, inductance_h: 0.005250698, force_constant_n_per_a: 8.673184}      # R, L: electrical; alpha: sweep
    stage: {stiffness_n_per_m: 3744.555, damping_n_s_per_m: 4.373913, mass_kg: 6.335}      # k, c: sweep; the mass weighed
    amplifier: {bandwidth_hz: 1775.156, damping_ratio: 0.9468891, supply_v: 24.0}      # electrical; supply: its rating
    nonlinear: {reference_excursion_m: 0.001, force_constant_coefficients: [-0.00308551, -0.01524483], stiffness_coefficients: [0.0003370996, 0.007897565]}      # nonlinear
    sense: {device: plant, channel: x}
    drive: {device: plant, channel: x}
    estimator: {kind: kalman}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
  y:
    coil: {resistance_ohm: 8.99784, inductance_h: 0.004943182, force_constant_n_per_a: 8.911956}      # R, L: electrical; alpha: sweep
    stage: {stiffness_n_per_m: 3652.936, damping_n_s_per_m: 3.578932, mass_kg: 6.335}      # k, c: sweep; the mass weighed
    amplifier: {bandwidth_hz: 1799.115, damping_ratio: 0.9478933, supply_v: 24.0}      # electrical; supply: its rating
    nonlinear: {reference_excursion_m: 0.001, force_constant_coefficients: [0.002985414, -0.01234545], stiffness_coefficients: [0.001968281, 0.005819101]}      # nonlinear
    sense: {device: plant, channel: y}
    drive: {device: plant, channel: y}
    estimator: {kind: kalman}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
# <<< commissioned

scan: circle:diameter=2mm,frequency=0.15Hz
