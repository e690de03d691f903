"""The closed loop (leader -> layer 1 -> layer 2 -> plant, fixed-step RK4) and its plain
reference implementation."""
