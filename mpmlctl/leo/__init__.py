"""The robot Leo: parameters (one source of truth), kinematics, dynamics and URDF."""
