"""The virtual robot: a simulator of the paper's car-like robot (raw counts, raw ADC
codes and truth). Parameters in :mod:`hal.virtual.params`, scenarios in
:mod:`hal.virtual.scenario`, the simulator in :mod:`hal.virtual.simulator`, the HAL
backend in :mod:`hal.virtual.backend`."""
