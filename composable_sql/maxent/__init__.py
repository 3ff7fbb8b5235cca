"""The maximum-entropy math, with no environment: soft values, SVGD, temperature schedules, exact soft value iteration
and the divergences that bound a composition.
"""
