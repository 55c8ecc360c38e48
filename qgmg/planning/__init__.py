"""Planning: task cost (eq. 1-2), planning cost c_plan, MPPI and the closed-loop MPC episode."""
