# The paper's biflex XY stage (section 4) behind an ADC/DAC board on a serial link, here emulated.
# The emulator runs on a pty, with the same simulated plant as config/sim-xy.yaml behind its converters:
#
#   python -m vcmd.hal.emulators.serial_board --cpu 1 &  # makes /tmp/vcmd-board0 (the url below), on CPU 1
#   vcmd run config/serial-emulated.yaml --scan circle:diameter=2mm,frequency=0.15Hz --duration 10 --json
#
# This runs in real time: the board's sample clock paces the loop (one frame per period).
# Start each run on a stage at rest: the biflex stage rings for ~10 s (zeta = 0.0128) after a job
# releases it, and the estimator assumes rest at enable (restart the emulator, or wait 20 s).
#
# At 2 kHz the sampled coil-voltage integral misses part of the amplifier's response to each DAC
# step; the estimator's default voltage_model_error_v (10 mV) accounts for it, so it leans on the
# spring model (0.3 um RMS instead of 140 um without that term, checked on sim).
# The protocol is in docs/serial-protocol.md; config/serial-bench.yaml is the real-hardware version.

loop:
  rate_hz: 2000             # the board streams at this rate. The host needs ~70 us of each 500 us tick.
                            # Measured on the idle 2-CPU dev VM, loop on CPU 0, emulator on CPU 1:
                            # 2 kHz with no overruns in 6 runs of 20 (most 1-15, worst 178), 2.5 kHz
                            # 8-11, 3 kHz 3, 4 kHz 54, 5 kHz 2620; all within 0.4 um RMS. A bare 2 kHz
                            # loop misses 0-17 periods per 10 s there: the overruns are the machine's.
  settle_s: 0.05            # held disabled at start while the converters' offsets are averaged
  realtime:
    cpus: [0]               # the loop on CPU 0 and the emulator on CPU 1 (its --cpu 1): sharing
                            # a CPU, each delays the other's sample by up to a tick

devices:
  board:
    driver: serial_adc
    url: /tmp/vcmd-board0   # the emulator's default --link; on a bench: /dev/serial/by-id/...
    # The three timeouts below are set for a pty on a shared machine, not for a bench. A pty passes
    # every write through a kernel worker thread, and on a busy machine that thread is not
    # scheduled for a while: on the 2-CPU dev VM, under a load average of 3-8 from other jobs, the
    # link went silent for 10-50 ms several times a minute and once for 207 ms (in both directions),
    # measured with `vcmd run --json` -> devices.board.max_silence_periods. At 2 periods (the
    # bench value, config/serial-bench.yaml) those stalls would trip every run here.
    write_timeout_s: 0.5          # a write blocked this long is a lost link
    command_timeout_s: 0.5        # the board zeroes its DACs if the host is quiet this long
    frame_deadline_periods: 1000  # no byte for 1000 sample periods (0.5 s): DAQ timeout (a fault)
    max_bad_frames: 8             # this many bad frames in a row: frame error (a fault)
    max_sequence_gap: 4           # up to 4 lost frames in a row are interpolated and counted
    channels:
      x:
        voltage_adc: 0
        current_adc: 1
        dac: 0
        encoder: 0                # the emulated validation encoder, 1 nm per count
        encoder_m_per_count: 1.0e-9
        voltage_range_v: 25.0     # the board's full scale: a reading there trips
        current_range_a: 2.5
        voltage_noise_v: 0.00064  # 1-sigma incl. quantisation: 0.6 mV noise + 16-bit LSB / sqrt(12)
        current_noise_a: 0.000079
        amplifier: {gain_a_per_v: 0.5, offset_a: 0.0, limit_a: 2.0}
      y:
        voltage_adc: 2
        current_adc: 3
        dac: 1
        encoder: 1
        encoder_m_per_count: 1.0e-9
        voltage_range_v: 25.0
        current_range_a: 2.5
        voltage_noise_v: 0.00064
        current_noise_a: 0.000079
        amplifier: {gain_a_per_v: 0.5, offset_a: 0.0, limit_a: 2.0}

  # Not used by vcmd: the plant the emulator puts behind the board's converters when started with
  # --config config/serial-emulated.yaml (without --config it uses these same values built in).
  emulated-plant:
    driver: sim
    stage: biflex-xy
    seed: 1
    amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}
    adc:
      bits: 16
      voltage_range_v: 25.0   # covers the amplifier supply: a clipped reading is a fault
      current_range_a: 2.5
      voltage_noise_v: 0.0006
      current_noise_a: 0.000076
      voltage_offset_v: 0.002
      current_offset_a: 0.00005
    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}

# The model vcmd controls with (as in config/sim-xy.yaml).
axes:
  x:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: board, channel: x}
    drive: {device: board, channel: x}
    estimator: {kind: kalman}          # see the note at the top
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
  y:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: board, channel: y}
    drive: {device: board, channel: y}
    estimator: {kind: kalman}          # see the note at the top
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}

scan: circle:diameter=2mm,frequency=0.15Hz
