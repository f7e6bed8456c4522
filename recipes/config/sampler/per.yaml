# HER + PER: TD-error priorities per transition (the learner feeds |delta| back), HER relabel.
name: per
alpha: 0.6
beta_init: 0.4            # importance-weight exponent, annealed linearly over all updates
beta_final: 1.0
eps: 1.0e-6               # added to every |delta|
