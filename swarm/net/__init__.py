"""The transports: Zenoh for the processes (:mod:`swarm.net.zenoh_bus`, the one module that
imports zenoh) and an in-memory, deterministic bus for the lockstep twin."""

#: The hub's port unless told otherwise (Zenoh's own default).
DEFAULT_PORT = 7447
