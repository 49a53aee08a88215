"""qsr-kinematics: probabilistic qualitative spatial relations with a kinematic DBN in JAX."""
