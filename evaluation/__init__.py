"""The evaluation layer: the deterministic closed loop and its plants, the paper's experiments, sweeps, reports, the
escape oracle, the nonlinear reference and the benchmarks. It uses the services' cores; nothing below imports it."""
