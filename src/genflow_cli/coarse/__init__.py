"""Coarse pose estimation (paper 3.1): rotation hypotheses, GMM resampling, scoring, translation from the box."""
