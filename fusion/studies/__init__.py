"""The orchestration above estimation, control and the simulator: the closed-loop control grid,
the calibration pipeline, the benchmarks, the training experiment grid and sweeps, the job
backends they run on, and their tables and plots."""
