# Uniform HER: a uniform trajectory, a uniform step, HER relabel (the paper's "HER" baseline).
name: uniform
