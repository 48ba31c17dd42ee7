"""The pure core: the abstraction map, the control law, the QP, the robot's kinematics and
neighbour search (docs/math.md).  Pure functions on numpy arrays; imports nothing of the
project above it and nothing of the network."""
