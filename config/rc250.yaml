# The paper's platform (Bonato, Marques, Constantinides, Section 5): the Celoxica RC250
# board with 4 external SRAM banks, 4 PEs with an 8-word buffer each, a 70 MHz clock,
# single precision, and the 14 Hz EKF epoch rate of Section 4 (1000 mm / 70 mm).
# The capacity is the paper's reported real-time scale (1.8k features at 14 Hz).
/**:
  ros__parameters:
    pes: 4
    buffer: 8
    banks: 4
    clock_mhz: 70.0
    precision: float32
    backend: emulate
    schedule: paper
    capacity: 1800
    rate_hz: 14.0
