# Energy-Based Prioritization: a trajectory with P(i) ∝ E_i^alpha, a uniform step, HER relabel.
name: ebp
alpha: 1.0
rank_based: false         # priorities from the energy rank instead of its value
eps: 0.0                  # floor added to every E_i (0 as in the paper)
