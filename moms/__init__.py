"""Pure numerics of the seed paper: ERA, CBSI, MOMS, ranking, reduction, LQG (no MuJoCo, MCAP or Rerun)."""
