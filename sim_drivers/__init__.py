"""sim_drivers package."""
