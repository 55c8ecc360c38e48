"""Learned models and how they are trained.

- ``gnn``: the one Encode-Process-Decode graph network core both models are built on;
- ``precision``: bfloat16 where the hardware runs it natively, and the hidden layers' linear
  kernel (plain or oneDNN's fused call) chosen once per inference copy;
- ``normalise``: the standardisers of the dynamics model's inputs and target, and their stats
  computed from training data (a JSON-able dict);
- ``dynamics_interface``: what the planner and stage 1 ask of any dynamics (``Dynamics``);
- ``dynamics``: the GNN dynamics network f̂(z_t, a_t), one step and its integration, checkpoints;
- ``gnn_dynamics``: ``GNNDynamics``, that network behind the dynamics interface (batched rollouts);
- ``diffusion``, ``query_graph``, ``generator``: the model generator M_θ(s_1, s_G) -- DDPM maths,
  the query graph z_{1-G} it reads, and ε_θ with its sampler;
- ``interaction_data``: the interaction-shard layout the dynamics model trains on;
- ``training``: the one trainer skeleton (checkpoints, resume, early stopping, loss picture);
  ``train_dynamics`` (``fit_dynamics``) and ``train_generator`` (``fit_generator``): each model's
  side of it; ``generator_split``: which labels the generator trains and validates on;
  ``checkpoint``: the one checkpoint layout and where a run keeps its models.
"""
