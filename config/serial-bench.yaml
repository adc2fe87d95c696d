# A real bench: the biflex XY stage, its two linear current amplifiers, and an ADC/DAC board on USB.
# The board speaks the serial_adc protocol (docs/serial-protocol.md). An EXAMPLE - measure and edit every
# value marked "measure" before the first run, then `vcmd check config/serial-bench.yaml`.
#
#   vcmd run config/serial-bench.yaml --scan circle:diameter=2mm,frequency=0.15Hz --duration 10
#
# The board's sample clock paces the loop: the board streams one frame per period at loop.rate_hz
# and vcmd runs one control tick per frame. Needs pyserial: pip install 'vcmd[serial]'.

loop:
  rate_hz: 5000             # what the board and the link carry: 2 axes + 2 encoders = 35 bytes/frame,
                            # about 5.7 kHz on a 2 Mbaud UART; USB CDC carries much more
  settle_s: 0.2             # held disabled while the converters' offsets are averaged (amplifiers off)
  realtime:
    priority: 80            # SCHED_FIFO: give the user LimitRTPRIO=80 (the systemd unit does)
    lock_memory: true

devices:
  board:
    driver: serial_adc
    # A by-id path survives re-plugging and other USB serial devices; not /dev/ttyACM0.
    url: /dev/serial/by-id/usb-vcmd_ADC-DAC_board_0001-if00
    # url: spy:///dev/ttyACM0?file=/tmp/serial.log   # the same, with every byte logged (pyserial spy://)
    baudrate: 2000000               # UART boards only; USB CDC ignores it
    connect_timeout_s: 1.0          # each handshake answer (HELLO, SCALING, CONFIGURE, START)
    write_timeout_s: 0.005          # a write blocked this long means the link is gone
    command_timeout_s: 0.02         # the board zeroes its DACs if it hears nothing for 20 ms
    frame_deadline_periods: 2.5     # no byte for 2.5 periods (0.5 ms at 5 kHz): DAQ timeout.
                                    # Check the link first: `vcmd run --json` reports
                                    # devices.board.max_silence_periods; keep the deadline above it.
    max_bad_frames: 8               # 8 CRC/framing errors in a row: frame error
    max_sequence_gap: 4             # up to 4 lost frames in a row are interpolated (and counted)
    channels:
      x:
        voltage_adc: 0              # board ADC channel on the x coil's voltage divider
        current_adc: 1              # ... on the x amplifier's current monitor output
        dac: 0                      # board DAC channel to the x amplifier's command input
        encoder: 0                  # validation encoder (remove for encoder-free operation)
        encoder_m_per_count: 5.0e-7 # measure: the encoder's resolution (here 0.5 um)
        voltage_scale_v_per_v: 4.0  # measure: coil volts per ADC-pin volt (a 4:1 divider)
        current_scale_a_per_v: 0.5  # measure: coil amperes per volt of the current monitor
        voltage_range_v: 40.0       # the coil-voltage full scale after the divider (10 V pins x 4)
        current_range_a: 5.0        # the current full scale (10 V pins x 0.5 A/V)
        voltage_noise_v: 0.002      # measure: 1-sigma with the amplifier off (vcmd run --record, hold)
        current_noise_a: 0.0002     # measure
        amplifier:                  # the linear current amplifier: its data sheet, then check
          gain_a_per_v: 0.5         #   transconductance, amperes per command volt
          offset_a: 0.0             #   measure: current at 0 V command, stage free
          limit_a: 2.0              #   its own current limit
      y:
        voltage_adc: 2
        current_adc: 3
        dac: 1
        encoder: 1
        encoder_m_per_count: 5.0e-7
        voltage_scale_v_per_v: 4.0
        current_scale_a_per_v: 0.5
        voltage_range_v: 40.0
        current_range_a: 5.0
        voltage_noise_v: 0.002
        current_noise_a: 0.0002
        amplifier: {gain_a_per_v: 0.5, offset_a: 0.0, limit_a: 2.0}

# The stage as commissioned (docs/estimator.md): R from a DC hold, L from a square wave, the stage
# from a step response or an impedance fit. These are the paper's values, not yours.
axes:
  x:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: board, channel: x}
    drive: {device: board, channel: x}
    # Below 10 kHz the sampled voltage integral misses part of the amplifier's response to each DAC
    # step; telling the observer the voltage is noisier makes it lean on the spring model (on the
    # simulator at 5 kHz: 0.26 um RMS with 0.01 V, 520 um with the converter's own 0.64 mV).
    estimator: {kind: kalman, voltage_noise_v: 0.01}
    # Tuned on the simulator at 10 kHz; with the board's extra sample of delay check the margin at
    # your rate before raising them (start at half and step up).
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
  y:
    coil:  {resistance_ohm: 9.1, inductance_h: 0.0042, force_constant_n_per_a: 8.81}
    stage: {stiffness_n_per_m: 3688.0, damping_n_s_per_m: 3.91, mass_kg: 6.335}
    sense: {device: board, channel: y}
    drive: {device: board, channel: y}
    estimator: {kind: kalman, voltage_noise_v: 0.01}
    pid: {kp: 10900.0, ki: 270000.0, kd: 126.0, derivative_filter_hz: 500.0}
    limits: {current_a: 2.0, position_m: [-0.006, 0.006], following_error_m: 0.0005}
