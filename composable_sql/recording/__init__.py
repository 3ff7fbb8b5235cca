"""Rollouts written as Rerun recordings, with the MuJoCo scene drawn from the model.
"""
