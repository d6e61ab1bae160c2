"""Simulated environments shared by data generation (data_tools) and evaluation (dit_policy.eval)."""
