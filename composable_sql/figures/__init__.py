"""Figures: the multi-goal picture, maze values, continuous paths and learning curves.
"""
