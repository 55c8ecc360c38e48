"""Learned models and how they are trained.

- ``gnn``: the one Encode-Process-Decode graph network core both models are built on;
- ``dynamics_interface``: what the planner and stage 1 ask of any dynamics (``Dynamics``);
- ``dynamics``: the GNN dynamics model f̂(z_t, a_t) and ``GNNDynamics`` behind that interface;
- ``diffusion``, ``query_graph``, ``generator``: the model generator M_θ(s_1, s_G) -- DDPM maths,
  the query graph z_{1-G} it reads, and ε_θ with its sampler;
- ``interaction_data``: the interaction-shard layout the dynamics model trains on;
- ``training``, ``train_dynamics``, ``train_generator``: the one trainer skeleton and each model's
  side of it; ``checkpoint``: the one checkpoint layout and where a run keeps its models.
"""
