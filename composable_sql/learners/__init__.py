"""The learners' update rules: soft Q-learning (SQL), DDPG, soft DQN, tabular soft Q- and Q-learning, and the replay
buffer they learn from.
"""
