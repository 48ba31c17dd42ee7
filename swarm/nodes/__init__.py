"""The nodes: a robot, the observer and the supervisor, each a plain object without I/O
(docs/architecture.md).  Inputs are decoded wire messages with their receive time and the
clock; outputs are wire messages and query replies.  The processes and the lockstep twin
run the very same node objects on two transports (:mod:`swarm.net`)."""
