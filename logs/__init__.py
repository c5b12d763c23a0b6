"""Recording every cycle to MCAP without blocking the loop, and reading, replaying logs."""
