"""The lockstep twin: the nodes of a run in one process on a simulated clock."""
