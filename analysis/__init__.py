"""Pure numerics of fixlab: the paper's models, bounds and zoom. No plotting, no I/O."""
