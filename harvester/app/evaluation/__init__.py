"""Evaluation on the simulated robot (application layer: may use ``sim_drivers``)."""

#: The fixed seeds of the perception accuracy test (``harvester sim accuracy``): 50 frames
#: per cultivar profile. Here, not in ``perception``, so the command line reads it cheaply.
PERCEPTION_SEEDS: tuple[int, ...] = tuple(range(7000, 7050))
