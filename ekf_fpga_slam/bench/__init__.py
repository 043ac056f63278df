"""The benchmarks (``ekf-fpga-slam bench``, ``make bench``): one module per measurement."""
