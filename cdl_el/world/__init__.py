"""The world the learner acts in, hidden from it: robot loading, URDF generation and editing,
and the plant (Pinocchio ABA)."""
