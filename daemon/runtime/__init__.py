"""The live daemon (``ftbridge run``): the pipeline and its clocks and pose sync, the zenoh outputs
and services, the recorder, scheduling and systemd.
"""
