"""Learners trained alongside the policy."""
