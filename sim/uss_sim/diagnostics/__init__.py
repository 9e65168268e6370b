"""Diagnostics: runs that explain a model's figures rather than produce them (`uss-sim-diagnose`).

What lives here is no baseline and no part of the shipped evaluation: each diagnostic changes the world or a
policy on purpose to measure how much one cause contributes to what `uss-eval` reports.
"""
