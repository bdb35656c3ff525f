"""Evaluation: the paper's protocol, its report, videos."""
