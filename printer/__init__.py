"""foamslicer's printer package: Marlin protocol, serial transport, jobs, logs."""
