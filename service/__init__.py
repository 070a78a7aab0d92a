"""The process: config, wiring, state machine, zenoh, recording, CLI, systemd glue."""
