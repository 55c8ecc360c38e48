"""Resolution optimisation: stage 1 (CMA-ES on dynamics accuracy) and stage 2 (Algorithm 1)."""
