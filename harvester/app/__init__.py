"""The application layer: the only place that composes states, drivers and the simulator."""
