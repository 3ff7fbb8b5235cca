"""Composition by Q-addition: the weighted Q-sum, its sampler fit, the divergence correction, the fitted bounds and the
pipeline that builds a ``composed`` registry entry.
"""
