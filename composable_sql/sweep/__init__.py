"""``csql sweep`` and ``csql sweep-report``: seeds x tasks x settings as Ray Tune trials, and their statistics over
seeds.
"""
