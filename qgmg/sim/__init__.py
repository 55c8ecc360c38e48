"""The tree (numpy, seeded) and the Taichi world that pushes it."""
