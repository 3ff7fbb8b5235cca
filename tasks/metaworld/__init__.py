"""Meta-World tasks: every v3 task by name and the reach variants for fine-tuning."""
