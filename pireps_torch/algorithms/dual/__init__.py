"""The PI-REPS dual (docs/algorithm.md §2 step 4), scale-free, batched over independent problems.

Each problem b has values A_b (N,) and features φ_b (N, d). With z = (A − θᵀφ)/(η+1) the dual is

    g(θ, η) = (η+1) · log mean exp(z) + η ε + θᵀφ̂,        η ≥ 0,

and the weights are w = softmax(z). At the optimum Σ w φ = φ̂ and, where the bound is active,
KL(w‖uniform) = ε. We solve it in the scale-free variables of §2 "Numerics": with
s = std(A), Ā = (A − max A)/s, the temperature in units of s is ν = 1/s + e^β (so η = s e^β ≥ 0)
and the multipliers are taken relative to it (θ = (η+1)θ̃), giving the objective (g − max A)/s =

    G(θ̃, β) = ν · [ log mean exp(z) + θ̃ᵀφ̂ + ε ] − ε/s,     z = Ā/ν − θ̃ᵀφ.

The modules:
- `problem`: `DualSolution`, the checks of the inputs and the scale-free problem they become;
- `objective`: G, its closed-form gradient and Hessian, the weights and KL, the stopping
  test and the identity check, once for every solver;
- `newton`: the batched damped Newton solver (the default);
- `lbfgs`: torch.optim.LBFGS per problem;
- `blocks`: `solve_dual`, which solves the problems in blocks, warm-starts large N from a
  subsample and gives failed problems the fallback weights.
"""

from pireps_torch.algorithms.dual.blocks import SOLVERS, solve_dual
from pireps_torch.algorithms.dual.problem import DualSolution, Workspace

__all__ = ["SOLVERS", "DualSolution", "Workspace", "solve_dual"]
