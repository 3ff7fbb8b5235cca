"""Training on a task: the loop (collect, update, evaluate, checkpoint), the algorithms by name, pre-fill, fine-tuning
and progress output.
"""
