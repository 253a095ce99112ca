"""The central-unit application: the loop, the session, sources, sinks, the summary, publishing,
configuration, the command line and the reference ground node. The paper's maths (power,
detection, network, adaptive allocation, calibration, experiments) live one level up in `covert/`."""
