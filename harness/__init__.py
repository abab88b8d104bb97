"""moms-harness side effects: MuJoCo plant, impulse tests, closed loop, MCAP, Rerun, CLI."""
