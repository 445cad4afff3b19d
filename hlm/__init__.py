"""High-level model: subtask graph, parametric MDP, exact synthesis, verification, guarantees."""
