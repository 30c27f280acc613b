"""The daemon: service loop, control socket, sd_notify, platform."""
