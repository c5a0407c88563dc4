"""Studies: comparisons of backends, the paper's reproduction, sweeps and fits to data.

May import every layer below the CLI."""
